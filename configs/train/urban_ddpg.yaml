# Independent DDPG per robot: the urban document's "single-agent RL" baseline (seeds/004, table
# 4.1), "DDPG trained per robot independently". Each robot acts and learns on its own local block
# (no messages: graph_obs false) with a local critic; the robots share one set of parameters
# (independent learners with parameter sharing). It commands (v, omega) directly (`command`
# mode), with the same trainer, networks and budget as the refinement module.
env: urban-v0
algorithm: ddpg
env_config:
  action_mode: command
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
