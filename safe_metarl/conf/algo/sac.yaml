# Recurrent SAC with burn-in (the paper's Algorithm 2). Defaults from its Experimental Setup.
name: sac
lr: 3.0e-4                 # actor and twin critics (Adam)
alpha_lr: 3.0e-4           # log-alpha (Adam)
gamma: 0.995
tau: 0.005                 # Polyak factor of the target critics
alpha_init: 1.0
min_alpha: 0.05            # floor of the automatically tuned entropy coefficient
target_entropy: null       # null: -action_dim
chunk_len: 50              # L: loss steps per replayed sequence
burn_in: 20                # K: steps that warm the recurrent states, masked from the loss
batch_size: 32             # sequences per gradient step
buffer_size: 100_000       # transitions (stored as buffer_size / chunk_len chunks of K+L+1 steps)
init_random_frames: 10_000 # uniform actions in [-1, 1] before the policy acts
train_freq: 16             # batched env steps per collector batch (frames = num_envs * train_freq)
gradient_steps: 8          # updates after every batch
max_grad_norm: 1.0         # actor and critics clipped separately
reward_scale: 1.0          # rewards are multiplied by this inside the loss
init_scale: 0.3            # initial policy std (pre-tanh)
