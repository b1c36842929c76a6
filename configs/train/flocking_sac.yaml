# Multi-agent SAC on flocking-v0 with the flocking document's appendix-A settings (seeds/003,
# table A1 and fig. 5.11, an ML-Agents SAC trainer): shared parameters, 2 x 128 networks, batch 256,
# buffer 100,000 transitions, learning rate 3e-4, tau 0.005, one gradient step per 10 agent
# transitions (steps_per_update 10), initial entropy coefficient 0.01 with automatic tuning,
# gamma 0.99. Twin Q critics on the local observation (ML-Agents SAC has no centralised critic).
#
# Not reproduced: `normalize: true` (the features are already in [-1, 1]) and the budget (the
# document's 5e8 steps; ours takes as long to train as the PPO preset, ~10 min on 2 cores: one
# gradient step of 256 per 10 agent transitions makes SAC ~15x slower per env step than PPO here).
env: flocking-v0
algorithm: sac
env_config:
  min_active_agents: 2
  max_active_agents: 12
algo:
  num_envs: 16
  total_env_steps: 100000    # 6,250 updates: ~10 min on 2 cores, as long as the PPO preset
  buffer_size: 100000
  batch_size: 256
  learning_starts: 5000
  agent_steps_per_update: 10.0
  gamma: 0.99
  tau: 0.005
  actor_lr: 0.0003
  critic_lr: 0.0003
  alpha_lr: 0.0003
  init_alpha: 0.01
  autotune_alpha: true
  hidden: "128,128"
  critic_input: local
run:
  seed: 0
  log_every: 250
  eval_every: 1250
  eval_episodes: 8
  checkpoint_every: 1250
