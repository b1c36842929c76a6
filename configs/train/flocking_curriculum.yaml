# Curriculum PPO on flocking-v0: the flocking document's three phases (seeds/003, section 5.10:
# stationary leader with minimal obstacles; moving leader with moderate obstacles; complex
# environments) growing the swarm from 2 to 12 drones, with the PPO preset's settings
# (flocking_ppo.yaml) and the same total budget, so the two compare at equal experience.
#
# All stages share one static config (12 follower slots), so they run in one compiled phase and only
# traced params change: the active drones, the leader moving or not, the obstacle counts and the
# episode length. A stage promotes when the mean episode length of the last `window` finished
# episodes reaches its threshold (the swarm survives: no collision, no disintegration), or after its
# budget of environment steps (summed over arenas; the four budgets are half the total). The last
# stage is the PPO preset's task: 2-12 drones drawn per episode, 4 discs and 2 rectangles, 2,000
# steps.
env: flocking-v0
algorithm: mappo
env_config: {}
algo:
  num_envs: 16
  rollout_len: 256
  chunk_len: 256
  total_env_steps: 1638400   # = flocking_ppo.yaml (400 updates)
  epochs: 3
  num_minibatches: 12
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
curriculum:
  window: 32
  stages:
    # ---- Phase 1 of the document: a stationary leader, minimal obstacles ---------------------------
    - name: still-2
      params: {num_active_agents: 2, leader_stationary: true, num_circle_obstacles: 0,
        num_rect_obstacles: 0, max_steps: 500}
      metric: episode_length
      threshold: 450
      budget: 163840
    - name: still-4
      params: {num_active_agents: 4, leader_stationary: true, num_circle_obstacles: 1,
        num_rect_obstacles: 0, max_steps: 500}
      metric: episode_length
      threshold: 450
      budget: 163840
    # ---- Phase 2: a moving leader, moderate obstacles ------------------------------------------------
    - name: moving-6
      params: {num_active_agents: 6, leader_stationary: false, num_circle_obstacles: 2,
        num_rect_obstacles: 1, max_steps: 1000}
      metric: episode_length
      threshold: 900
      budget: 245760
    - name: moving-9
      params: {num_active_agents: 9, leader_stationary: false, num_circle_obstacles: 3,
        num_rect_obstacles: 1, max_steps: 1500}
      metric: episode_length
      threshold: 1350
      budget: 245760
    # ---- Phase 3: the full task (= flocking_ppo.yaml's env) ------------------------------------------
    - name: full
      params: {num_active_agents: 0, min_active_agents: 2, max_active_agents: 12,
        leader_stationary: false, num_circle_obstacles: 4, num_rect_obstacles: 2, max_steps: 2000}
run:
  seed: 0
  log_every: 5
  eval_every: 50
  eval_episodes: 8
  checkpoint_every: 50
