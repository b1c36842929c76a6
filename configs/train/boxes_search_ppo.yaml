# The searching module of the modular foraging document (seeds/001, section 3.3.1): PPO on
# boxes-v0's search sub-task. Every robot drives its own wheels from its own observation (shared
# parameters, local critic: IPPO) and earns eq. 1-2: the change in its front light readings LS0
# and LS7 plus 1.1 while either passes FindThreshold 0.85. Nothing is gripped in this sub-task;
# in the whole task the FSM (stigmax.policies.boxes.BoxesFSM) hands over to its scripted Gripping
# as soon as a front reading passes the threshold.
#
# Feed-forward actor and critic (the document's fig. 3: "fully connected layers"; it gives no
# sizes, we use 2 x 64). Robots start anywhere in the arena among 1-10 static boxes (drawn per
# episode: the end of a foraging run leaves few, faint boxes, which a module trained on a full
# arena never meets); 16 s episodes.
# The document gives no PPO hyper-parameters: these are the common continuous-control defaults.
env: boxes-v0
algorithm: mappo
env_config:
  task: search
  min_boxes: 1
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
