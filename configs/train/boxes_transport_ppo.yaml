# The transporting module of the modular foraging document (seeds/001, section 3.3.2): PPO on
# boxes-v0's transport sub-task. Every robot starts gripping a box at a random place at least
# 0.8 m from the nest: two pairs share big boxes, the other four carry small ones alone. Reward
# eq. 3-7: progress toward the nest (m), 0.1 in the nest alone or 0.15 with a partner (eq. 3, 6),
# cos(angle to the nest)/1000, and for a pair eq. 5's distance reward that keeps the two robots
# 0.035-0.1 m apart (a gap beyond 0.25 m drops the box). A delivered or dropped box comes back
# gripped at a new place: the next sub-episode. The document's input is the distance and angle to
# the nest; ours is boxes-v0's full observation (the same network acts in the whole task).
#
# Feed-forward 2 x 64 networks, shared parameters, local critic (IPPO); 16 s episodes. The
# document gives no PPO hyper-parameters: these are the common continuous-control defaults.
env: boxes-v0
algorithm: mappo
env_config:
  task: transport
  num_big_boxes: 2
  max_steps: 500          # 16 s at the 32 ms step
algo:
  num_envs: 16
  rollout_len: 128
  chunk_len: 128          # feed-forward: no BPTT chunks
  total_env_steps: 614400 # 300 updates of 16 x 128 env steps
  epochs: 4
  num_minibatches: 4      # 16 envs x 8 robots x 128 steps = 16,384 rows: 4 batches of 4,096
  gamma: 0.99
  gae_lambda: 0.95
  actor_lr: 0.0003
  critic_lr: 0.0003
  anneal_lr: true
  clip_eps: 0.2
  ent_coef: 0.0
  hidden: 64
  mlp_layers: 2
  recurrent: false
  layer_norm: false
  critic: local
run:
  seed: 0
  log_every: 10
  eval_every: 50
  eval_episodes: 8
  checkpoint_every: 50
