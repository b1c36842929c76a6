# PPO on flocking-v0 with the flocking document's appendix-A settings (seeds/003, table A1 and
# fig. 5.10, an ML-Agents PPO trainer): shared parameters, feed-forward 2 x 128 networks, learning
# rate 3e-4 annealed linearly, beta (entropy) 0.01, epsilon (clip) 0.2, lambda 0.9, 3 epochs,
# gamma 0.99, time horizon 256, batch 4096.
#
# ML-Agents' PPO gives every agent a critic on its own observation, so this is IPPO (critic: local);
# `--set algo.critic=centralized` makes it MAPPO. Not reproduced: the linear epsilon schedule (our
# clip is constant), `normalize: true` (the 54 features are already in [-1, 1]) and the budget
# (the document's max_steps 5e10 is far beyond a CPU; ours is what trains in ~10 min on 2 cores).
#
# The swarm size is drawn per episode in [2, 12] (the document's randomised drone count).
env: flocking-v0
algorithm: mappo
env_config:
  min_active_agents: 2
  max_active_agents: 12
algo:
  num_envs: 16
  rollout_len: 256        # ML-Agents time_horizon
  chunk_len: 256          # feed-forward: no BPTT chunks
  total_env_steps: 1638400   # 400 updates of 16 x 256 env steps: ~10 min on 2 cores
  epochs: 3
  num_minibatches: 12     # 16 envs x 12 agents x 256 steps = 49,152 rows: 12 batches of 4,096
  gamma: 0.99
  gae_lambda: 0.9
  actor_lr: 0.0003
  critic_lr: 0.0003
  anneal_lr: true
  clip_eps: 0.2
  ent_coef: 0.01
  hidden: 128
  mlp_layers: 2
  recurrent: false
  layer_norm: false
  critic: local
run:
  seed: 0
  log_every: 5
  eval_every: 50
  eval_episodes: 8
  checkpoint_every: 50
