"""safe_metarl: TorchRL components for meta-RL of input-constrained control barrier functions.

The package is layered so that data flows one way::

    systems/   the maths of each scenario (f, g, barriers, CLF, input set) as torch functions
    safety/    ICCBF recursion, time-sampled margin, QP backends (know systems, not envs)
    envs/      batched TorchRL environments built on systems/
    transforms/ the SafetyFilter transform: class-K gains in, safe control out
    modules/   backbones (GRU, LSTM, Mamba2, MLP) and actor/critic factories
    algos/     the training loops (PPO, SAC)
"""

__version__ = "0.1.0"
