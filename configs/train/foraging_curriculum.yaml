# Recurrent MAPPO on foraging-v0 through the source document's curriculum (seeds/000): 17 environment
# configurations in 3 phases. Phase 1: one agent learns pickup, delivery and obstacles. Phase 2: a small
# swarm learns to share the work and lay trails. Phase 3: the full swarm with many resources and
# obstacles, ending on the default scenario (the evaluation target).
#
# Each phase has its own static settings (env_config: agent slots; num_envs: parallel arenas) and is
# compiled once; within a phase the stages change traced params only (active agents, food distance,
# obstacles, episode length). Phase 1 runs 128 one-agent arenas, so a single learner gets 128 agents'
# worth of experience per step instead of idling 15 of 16 slots. A stage promotes when the mean food
# delivered over the last `window` finished episodes reaches its threshold, or after its budget of
# environment steps (summed over arenas), whichever comes first; the last stage of a phase moves on to
# the next phase the same way. Parameters and optimiser state carry over everywhere.
env: foraging-v0
env_config: {}
algo:
  num_envs: 32
  rollout_len: 40
  chunk_len: 10
  total_env_steps: 1536000   # summed over phases
  epochs: 4
  num_minibatches: 1
  actor_lr: 0.0005
  critic_lr: 0.0005
  clip_eps: 0.2
  ent_coef: 0.01
  max_grad_norm: 10.0
  hidden: 32
  layer_norm: false
  recurrent: true
  critic: centralized
curriculum:
  window: 32
  stages:
    # ---- Phase 1: a single agent (128 one-agent arenas) ------------------------------------------
    - name: p1-pickup-near
      env_config: {num_agents: 1}
      num_envs: 128
      params: {num_active_sources: 1, food_min_distance: 3.0, num_circle_obstacles: 0, num_rect_obstacles: 0,
        max_steps: 200}
      metric: food_delivered
      threshold: 2.0
      budget: 51200
    - name: p1-deliver-mid
      env_config: {num_agents: 1}
      num_envs: 128
      params: {num_active_sources: 1, food_min_distance: 5.0, num_circle_obstacles: 0, num_rect_obstacles: 0,
        max_steps: 250}
      metric: food_delivered
      threshold: 2.0
      budget: 51200
    - name: p1-deliver-far
      env_config: {num_agents: 1}
      num_envs: 128
      params: {num_active_sources: 1, food_min_distance: 7.0, num_circle_obstacles: 0, num_rect_obstacles: 0,
        max_steps: 300}
      metric: food_delivered
      threshold: 2.0
      budget: 51200
    - name: p1-two-sources
      env_config: {num_agents: 1}
      num_envs: 128
      params: {num_active_sources: 2, food_min_distance: 7.0, num_circle_obstacles: 0, num_rect_obstacles: 0,
        max_steps: 300}
      metric: food_delivered
      threshold: 2.0
      budget: 51200
    - name: p1-one-obstacle
      env_config: {num_agents: 1}
      num_envs: 128
      params: {num_active_sources: 2, food_min_distance: 7.0, num_circle_obstacles: 1, num_rect_obstacles: 0,
        max_steps: 300}
      metric: food_delivered
      threshold: 2.0
      budget: 51200
    - name: p1-obstacles
      env_config: {num_agents: 1}
      num_envs: 128
      params: {num_active_sources: 3, food_min_distance: 7.0, num_circle_obstacles: 3, num_rect_obstacles: 1,
        max_steps: 300}
      metric: food_delivered
      threshold: 2.0
      budget: 51200
    # ---- Phase 2: a small swarm (8 slots, 2 to 8 active; 64 arenas) ----------------------------
    - name: p2-pair
      env_config: {num_agents: 8}
      num_envs: 64
      params: {num_active_agents: 2, num_active_sources: 1, food_min_distance: 7.0, num_circle_obstacles: 0,
        num_rect_obstacles: 0, max_steps: 400}
      metric: food_delivered
      threshold: 6.0
      budget: 51200
    - name: p2-four-one-source
      env_config: {num_agents: 8}
      num_envs: 64
      params: {num_active_agents: 4, num_active_sources: 1, food_min_distance: 7.0, num_circle_obstacles: 1,
        num_rect_obstacles: 0, max_steps: 400}
      metric: food_delivered
      threshold: 10.0
      budget: 51200
    - name: p2-four-two-sources
      env_config: {num_agents: 8}
      num_envs: 64
      params: {num_active_agents: 4, num_active_sources: 2, food_min_distance: 7.0, num_circle_obstacles: 2,
        num_rect_obstacles: 0, max_steps: 400}
      metric: food_delivered
      threshold: 12.0
      budget: 51200
    - name: p2-six-obstacles
      env_config: {num_agents: 8}
      num_envs: 64
      params: {num_active_agents: 6, num_active_sources: 2, food_min_distance: 7.0, num_circle_obstacles: 3,
        num_rect_obstacles: 1, max_steps: 450}
      metric: food_delivered
      threshold: 16.0
      budget: 51200
    - name: p2-eight-three-sources
      env_config: {num_agents: 8}
      num_envs: 64
      params: {num_active_agents: 8, num_active_sources: 3, food_min_distance: 7.0, num_circle_obstacles: 3,
        num_rect_obstacles: 1, max_steps: 500}
      metric: food_delivered
      threshold: 22.0
      budget: 51200
    # ---- Phase 3: the full swarm (16 agents, 32 arenas), ending on the default scenario ---------
    - name: p3-twelve
      params: {num_active_agents: 12, num_active_sources: 3, food_min_distance: 7.0, num_circle_obstacles: 3,
        num_rect_obstacles: 1, max_steps: 500}
      metric: food_delivered
      threshold: 35.0
      budget: 128000
    - name: p3-sixteen
      params: {num_active_agents: 16, num_active_sources: 3, food_min_distance: 7.0, num_circle_obstacles: 3,
        num_rect_obstacles: 1, max_steps: 500}
      metric: food_delivered
      threshold: 45.0
      budget: 128000
    - name: p3-far-food
      params: {num_active_agents: 16, num_active_sources: 3, food_min_distance: 8.0, num_circle_obstacles: 4,
        num_rect_obstacles: 1, max_steps: 500}
      metric: food_delivered
      threshold: 45.0
      budget: 128000
    - name: p3-dense-circles
      params: {num_active_agents: 16, num_active_sources: 3, food_min_distance: 7.0, num_circle_obstacles: 6,
        num_rect_obstacles: 1, max_steps: 500}
      metric: food_delivered
      threshold: 45.0
      budget: 128000
    - name: p3-dense-all
      params: {num_active_agents: 16, num_active_sources: 3, food_min_distance: 7.0, num_circle_obstacles: 6,
        num_rect_obstacles: 3, max_steps: 500}
      metric: food_delivered
      threshold: 40.0
      budget: 128000
    - name: p3-target
      params: {}
run:
  seed: 0
  log_every: 10
  eval_every: 100
  eval_episodes: 16
  checkpoint_every: 100
