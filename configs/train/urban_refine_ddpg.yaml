# The refinement level of the urban document's hierarchical policy (seeds/004, section 3.2 item
# 4): multi-agent DDPG (shared parameters, deterministic tanh actor, one Q critic, target networks
# with Polyak averaging, Gaussian exploration noise) learning a correction delta to a coarse
# (v, omega) command: a = coarse + refine_scale * delta. In `refine` mode the coarse command is the
# env's suggestion (the nearest remaining waypoint); the actor reads the local block, whose last
# two features are that command, so at execution the hierarchical policy hands it the MAPPO
# module's command instead (policies/urban.py).
#
# The document's DDPG learning rates are 1e-5 for a long run; for this budget we use 3e-4.
env: urban-v0
algorithm: ddpg
env_config:
  action_mode: refine
  graph_obs: false
algo:
  num_envs: 8
  total_env_steps: 60000     # 150 episodes of 400 steps
  buffer_size: 200000
  batch_size: 256
  learning_starts: 4000
  agent_steps_per_update: 40.0
  gamma: 0.99
  tau: 0.005
  actor_lr: 0.0003
  critic_lr: 0.0003
  noise: gaussian
  noise_std: 0.2
  hidden: "128,128"
  critic_input: local
run:
  seed: 0
  log_every: 100
  eval_every: 500
  eval_episodes: 8
  checkpoint_every: 500
