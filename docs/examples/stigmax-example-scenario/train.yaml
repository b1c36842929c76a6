# `stigmax train docs/examples/stigmax-example-scenario/train.yaml`: feed-forward MAPPO on line-v0.
env: line-v0
algorithm: mappo
env_config:
  num_agents: 4
algo:
  num_envs: 16
  rollout_len: 20
  total_env_steps: 64000
  chunk_len: 10
  recurrent: false
  hidden: 32
  layer_norm: false
  epochs: 4
run:
  log_every: 10
  eval_every: 50
  eval_episodes: 16
