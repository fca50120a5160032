# Recurrent SAC with burn-in (the paper's Algorithm 2). Defaults from its Experimental Setup.
name: sac
lr: 1.0e-3                 # twin critics, and the actor unless actor_lr is set (Adam)
actor_lr: 1.0e-4           # null: lr. A slow actor lets the critic lead (see sac.py, item 10)
alpha_lr: 3.0e-4           # log-alpha (Adam)
gamma: 0.995
tau: 0.005                 # Polyak factor of the target critics
alpha_init: 0.05           # start at the floor (see sac.py, item 10)
min_alpha: 0.05            # floor of the automatically tuned entropy coefficient
target_entropy: null       # null: -action_dim
chunk_len: 50              # L: loss steps per replayed sequence
burn_in: 20                # K: steps that warm the recurrent states, masked from the loss
batch_size: 32             # sequences per gradient step
buffer_size: 100_000       # transitions (stored as buffer_size / chunk_len chunks of K+L+1 steps)
init_random_frames: 2048   # uniform actions in [-1, 1] before the policy acts
train_freq: 16             # batched env steps per collector batch (frames = num_envs * train_freq)
gradient_steps: 4          # updates after every batch (replay ratio 4 * 32 * 50 / 512 = 12.5)
max_grad_norm: 1.0         # actor and critics clipped separately
reward_scale: 1.0          # rewards are multiplied by this inside the loss
init_scale: 0.3            # initial policy std (pre-tanh)
checkpoint_buffer: true    # save the replay buffer in checkpoints (resume keeps its experience)
checkpoint_buffer_max_mb: 1024  # ... unless it holds more than this (then it is refilled)
privileged_critic: false   # the Q critics read the true state, hidden params and time left (asymmetric actor-critic)
max_scale: null            # upper bound of the policy std (pre-tanh); null: unbounded
noise_period: 1            # steps each exploration draw is held (1: white noise; see modules/exploration.py)
lmbda: 0.0                 # 0: TD(0) targets (Algorithm 2); > 0: TD(lambda) along the replayed sequence
anchor_coef: 0.0           # > 0: penalise the policy mean's squared distance from the fixed gains (pre-tanh)
