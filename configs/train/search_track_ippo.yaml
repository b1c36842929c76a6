# IPPO on search-track-v0 with the search-and-track document's settings (seeds/002, table 1 and
# fig. 7): one shared convolutional actor and one convolutional critic on the drone's own maps
# (three conv + 2x2 max-pool + ReLU stages, then two hidden layers), clip 0.1, 3 PPO epochs, value
# coefficient 0.5, entropy 0.01, GAE lambda 0.99, gamma 0.99, reverse-KL coefficient 0.01.
#
# Not given by the document, chosen here: learning rate, layer widths, rollout shape and budget.
# The lr of 1e-3 and 4 mini-batches (12 Adam steps per update) learned visibly faster in a 60k-step
# pilot than 3e-4 and 2 (base reward +0.12 against +0.03). On the document's 32 x 32 world this
# config's draft trained at ~60 env steps/s with 4 drones on a 2-core CPU; the experiment
# (configs/experiments/search_track.yaml) runs it on a half-scale world instead.
#
# Cases: `--set env_config.spf_mode=obs|none`, `--set env_config.num_agents=N`.
# MAPPO (the centralized critic the document could not finish): `--set algo.critic=centralized`;
# the critic then reads the global state (own maps, the base's maps, true drone and target cells,
# time), a (C + 7)-channel grid.
env: search-track-v0
env_config:
  num_agents: 4
  spf_mode: obs_reward
algo:
  num_envs: 8
  rollout_len: 64
  chunk_len: 64           # feed-forward: no BPTT chunks
  total_env_steps: 409600  # 800 updates of 8 x 64 env steps
  epochs: 3
  num_minibatches: 4
  gamma: 0.99
  gae_lambda: 0.99
  actor_lr: 0.001
  critic_lr: 0.001
  clip_eps: 0.1
  vf_coef: 0.5
  ent_coef: 0.01
  kl_coef: 0.01
  encoder: cnn
  cnn_channels: [8, 16, 16]
  hidden: 64
  mlp_layers: 2
  recurrent: false
  layer_norm: false
  critic: local           # IPPO, as in the document
run:
  seed: 0
  log_every: 20
  eval_every: 20
  eval_episodes: 8
  eval_deterministic: false   # a barely trained categorical policy's argmax is degenerate
  checkpoint_every: 40
