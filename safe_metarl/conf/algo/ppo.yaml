# Recurrent PPO with burn-in (the paper's Algorithm 1). Defaults from its Experimental Setup.
name: ppo
lr: 3.0e-4
lr_schedule: constant      # constant | linear (decay to 0 over total_frames)
gamma: 0.995
lmbda: 0.95
clip_epsilon: 0.2
entropy_coef: 0.01
critic_coef: 0.5
rollout_len: 200           # T: steps per env per rollout
chunk_len: 50              # L: steps per training sequence (T must be a multiple)
burn_in: 20                # K: steps that warm the recurrent state, masked from the loss
minibatch_chunks: 32       # sequences per minibatch
epochs: 10
max_grad_norm: 0.5
target_kl: 0.03            # stop the epoch loop when the approximate KL exceeds this
reward_scale: 0.1          # rewards are multiplied by this inside the loss
init_scale: 0.1            # initial policy std (pre-tanh): wider exploration makes most QPs infeasible
privileged_critic: false   # the critic reads the true state, hidden params and time left (asymmetric actor-critic)
bootstrap_truncation: true # bootstrap V(s_T) where the horizon cuts an episode (false: the horizon ends the task)
max_scale: null            # upper bound of the policy std (pre-tanh); null: unbounded
noise_period: 1            # steps each exploration draw is held (1: white noise; see modules/exploration.py)
