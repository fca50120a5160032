# @package _global_
# SAC on cruise control. With the paper's defaults SAC leaves the thin feasible set of gains:
# the entropy floor (0.05) outweighs the fuel it could save, and a critic that is convex in
# the action off its data pays the actor for spreading. What makes it learn (measured, see
# docs/algorithms/sac.md):
# - no entropy floor, a low target entropy and a bounded std (max_scale 0.1): exploration
#   cannot grow past what is safe;
# - reward_scale 1: the critic's targets stay O(1) (with 100 the Q head was still far from
#   the returns' scale after 200k frames);
# - TD(lambda 0.95) targets along the replayed sequence: consequences ~20 steps away in one
#   update instead of a chain of bootstrapped critics;
# - an anchor to the fixed gains on the class-K gains only (anchor_coef per dimension
#   [theta_0, theta_1, theta_2, c_V]): a wrong step in a class-K gain makes the QP
#   infeasible, and the critic points them the myopic way (brake less now, more later);
#   the CLF gain's row has a slack, so it is left free, and SAC learns it.
total_frames: 200_000
algo:
  min_alpha: 0.0
  alpha_init: 1.0e-4
  target_entropy: -12
  reward_scale: 1.0
  init_scale: 0.05
  max_scale: 0.1
  actor_lr: 2.0e-5
  lmbda: 0.95
  anchor_coef: [10.0, 10.0, 10.0, 0.0]
