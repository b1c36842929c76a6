# The coarse level of the urban document's hierarchical policy (seeds/004, section 3.2): MAPPO on a
# 3-round graph-convolution encoder over the lossy communication graph (encoder: gcn; mlp_layers
# is the number of message rounds), choosing each robot's coarse option every step: which of its
# remaining waypoints (by rank of geodesic distance) or which quarter of the block to head for,
# or hold. The env turns the option into a (v, omega) command (urban.coarse_command); the
# refinement module (urban_refine_ddpg.yaml) corrects it at execution.
#
# Decentralized at execution: each robot's embedding reads only its own observation and the
# messages delivered to it (nets.GraphEncoder); the critic is centralized (the global state).
# The document's MAPPO learning rate is 1e-4 with no other setting given; ours are common
# defaults (3e-4, 4 epochs, 4 minibatches of whole swarms), feed-forward, no LayerNorm (3x
# faster on CPU).
env: urban-v0
algorithm: mappo
env_config:
  action_mode: coarse
algo:
  num_envs: 16
  rollout_len: 64
  chunk_len: 64           # feed-forward: no BPTT chunks
  total_env_steps: 204800   # 200 updates of 16 x 64 env steps (512 episodes of 100 s)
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
  mlp_layers: 3           # gcn: message rounds (the document's 3-layer GCN)
  recurrent: false
  layer_norm: false
  critic: centralized
  encoder: gcn
run:
  seed: 0
  log_every: 10
  eval_every: 50
  eval_episodes: 8
  checkpoint_every: 50
