# MAPPO without the graph encoder: the urban document's "MAPPO (no GCN)" baseline (seeds/004,
# table 4.1) and the coarse level of the "no GCN" ablation. The same coarse options, trainer and
# budget as urban_coarse_gcn.yaml, but each robot's actor is an MLP on its local block only
# (graph_obs: false drops the message block; at evaluation the policy reads the local block, a
# declared prefix of the full observation).
env: urban-v0
algorithm: mappo
env_config:
  action_mode: coarse
  graph_obs: false
algo:
  num_envs: 16
  rollout_len: 64
  chunk_len: 64
  total_env_steps: 204800
  epochs: 4
  num_minibatches: 4
  gamma: 0.99
  gae_lambda: 0.95
  actor_lr: 0.0003
  critic_lr: 0.0003
  anneal_lr: true
  clip_eps: 0.2
  ent_coef: 0.01
  hidden: 64
  mlp_layers: 2
  recurrent: false
  layer_norm: false
  critic: centralized
  encoder: mlp
run:
  seed: 0
  log_every: 10
  eval_every: 50
  eval_episodes: 8
  checkpoint_every: 50
