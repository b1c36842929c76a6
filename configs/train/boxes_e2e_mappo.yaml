# Beyond the modular foraging document (seeds/001): one end-to-end policy for the whole task, no
# finite-state machine. MAPPO on boxes-v0's forage task: each robot's actor reads its own
# observation and drives its wheels all the time; the env grips on contact, anchors the first
# robot at a big box and releases at the nest, so searching, gripping, waiting and carrying must
# all be learned from one reward. The critic reads the global state (centralized).
#
# Reward: the modules' own terms by phase (eq. 1's light shaping while free, eq. 3-7 while
# carrying) plus 5 per delivery to each carrier. Eq. 2's find bonus is set to 0 here: with it, a
# robot that hovers just short of gripping collects 1.1 per step for ever, more than any delivery
# brings (the FSM avoids this by handing over to Gripping at the threshold). What remains is
# potential-based shaping (light and nest-distance changes) plus the delivery reward, whose
# optimum is to deliver. Each training episode draws 1-10 boxes, and delivered boxes reappear
# (respawn) so that density holds over its 48 s; the experiment evaluates without respawn.
env: boxes-v0
algorithm: mappo
env_config:
  task: forage
  respawn: true
  min_boxes: 1            # 1-10 boxes per episode
  find_reward: 0.0
  delivery_reward: 5.0
  max_steps: 1500         # 48 s at the 32 ms step
algo:
  num_envs: 16
  rollout_len: 128
  chunk_len: 128          # feed-forward: no BPTT chunks
  total_env_steps: 819200   # 400 updates of 16 x 128 env steps
  epochs: 4
  num_minibatches: 4
  gamma: 0.99
  gae_lambda: 0.95
  actor_lr: 0.0003
  critic_lr: 0.0003
  anneal_lr: true
  clip_eps: 0.2
  ent_coef: 0.0
  hidden: 128
  mlp_layers: 2
  recurrent: false
  layer_norm: false
  critic: centralized
run:
  seed: 0
  log_every: 10
  eval_every: 100
  eval_episodes: 8
  checkpoint_every: 100
