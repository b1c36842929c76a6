# Multi-agent DDPG on flocking-v0, for comparison with the SAC preset (flocking_sac.yaml): the same
# env, swarm sizes, budget, buffer, batch, update ratio and networks; shared parameters, one
# deterministic tanh actor and one Q critic on the local observation, target actor and critic with
# Polyak tau 0.005, gamma 0.99. DDPG's own settings are the common ones (TD3 / CleanRL): learning
# rates 1e-3 and Gaussian exploration noise of std 0.1 on the [-1, 1]-scaled action (`noise: ou`
# switches to an Ornstein-Uhlenbeck process, theta 0.15, sigma 0.2).
#
# Not from the flocking document (it trains PPO and SAC only); ~10 min on 2 cores, like the SAC preset.
env: flocking-v0
algorithm: ddpg
env_config:
  min_active_agents: 2
  max_active_agents: 12
algo:
  num_envs: 16
  total_env_steps: 100000    # 6,250 updates, as the SAC preset
  buffer_size: 100000
  batch_size: 256
  learning_starts: 5000
  agent_steps_per_update: 10.0
  gamma: 0.99
  tau: 0.005
  actor_lr: 0.001
  critic_lr: 0.001
  noise: gaussian
  noise_std: 0.1
  ou_theta: 0.15
  ou_sigma: 0.2
  hidden: "128,128"
  critic_input: local
run:
  seed: 0
  log_every: 250
  eval_every: 1250
  eval_episodes: 8
  checkpoint_every: 1250
