name: flocking
description: 'Follower drones learn to flock around a waypoint-flying leader from
  54 local raycast features (shared-parameter PPO and SAC with the document''s appendix-A
  settings, and PPO through a 2 -> 12 drone curriculum), and are compared with Reynolds''
  Boids, Vicsek, Couzin''s zones and Olfati-Saber''s potential flocking on the same
  episodes.

  '
source: seeds/003_a6054cd525b2f47b.txt
env: flocking-v0
env_config:
  extended_obs: true
seed: 0
episodes: 16
alpha: 0.05
training:
  ppo:
    config: configs/train/flocking_ppo.yaml
    seeds:
    - 0
    - 1
    factors:
      algorithm: ppo
      curriculum: false
  sac:
    config: configs/train/flocking_sac.yaml
    seeds:
    - 0
    - 1
    factors:
      algorithm: sac
      curriculum: false
  ppo_curriculum:
    config: configs/train/flocking_curriculum.yaml
    seeds:
    - 0
    - 1
    factors:
      algorithm: ppo
      curriculum: true
training_report:
  eval_metric: eval/cumulative_reward
  stability_metric: episode/cumulative_reward
  drop_threshold: 0.1
studies:
- name: algorithms
  title: 1. PPO vs SAC vs curriculum PPO
  question: 'On the training task (a moving leader, 4 discs and 2 rectangles, 2,000-step
    episodes), which algorithm''s followers earn the most reward, survive longest
    and flock best (random actions as the floor)?

    '
  finding: 'PPO reaches a far higher cumulative reward than SAC (tab. 6.2: 164k vs
    ~18k; tab. 6.5: 261k vs 33k), and curriculum PPO the highest (tab. 6.5: 310k,
    "37.2 % higher mean reward than baseline PPO"; section 6.3.1: "around 15 % improvement
    over direct PPO").

    '
  factors:
    policy:
    - ppo
    - sac
    - ppo_curriculum
    - random
  metrics:
  - cumulative_reward
  - episode_length
  - collisions
  - order
  - cohesion
  - leader_error
  - fragmentation
  analyses:
  - test: anova1
    metric: cumulative_reward
    factor: policy
    expect: significant
  - test: welch
    metric: cumulative_reward
    factor: policy
    reference: ppo
    expect:
      sac: lower
      ppo_curriculum: higher
      random: lower
  - test: welch
    metric: episode_length
    factor: policy
    reference: ppo
    expect:
      sac: lower
      random: lower
  - test: iqm
    metric: cumulative_reward
    factor: policy
  figures:
  - kind: bars
    metrics:
    - cumulative_reward
    - episode_length
    - order
    x: policy
  - kind: training
    trainings:
    - ppo
    - sac
    - ppo_curriculum
    metric: eval/cumulative_reward
  - kind: training
    trainings:
    - ppo
    - sac
    - ppo_curriculum
    metric: episode/cumulative_reward
- name: classical
  title: 2. Learned vs classical flocking models in static and moving-obstacle worlds
  question: 'Do the learned followers collide less and align better than Boids, Vicsek,
    Couzin and Olfati-Saber, especially among moving obstacles?

    '
  finding: '"MARL-based flocking outperforms classical models in adaptability, achieving
    40 % fewer collisions and 25 % better alignment in dynamic environments" (section
    7.1.2; the document shows no table or test behind it).

    '
  factors:
    policy:
    - ppo
    - ppo_curriculum
    - boids
    - vicsek
    - couzin
    - olfati_saber
    condition:
      static: {}
      moving obstacles:
        obstacle_speed: 1.0
  fixed:
    end_on_collision: false
    end_on_disintegration: false
    max_steps: 1000
  metrics:
  - collisions
  - order
  - cohesion
  - min_separation
  - leader_error
  - fragmentation
  - cumulative_reward
  analyses:
  - test: welch
    metric: collisions
    factor: policy
    reference: ppo
    where:
      condition: moving obstacles
    expect:
      boids: higher
      vicsek: higher
      couzin: higher
      olfati_saber: higher
  - test: welch
    metric: order
    factor: policy
    reference: ppo
    where:
      condition: moving obstacles
    expect:
      boids: lower
      vicsek: lower
      couzin: lower
      olfati_saber: lower
  - test: anova2
    metric: collisions
    factors:
    - policy
    - condition
  - test: anova2
    metric: order
    factors:
    - policy
    - condition
  figures:
  - kind: bars
    metrics:
    - collisions
    - order
    x: policy
    hue: condition
  - kind: bars
    metrics:
    - cohesion
    - leader_error
    - fragmentation
    x: policy
    hue: condition
  notes: 'Collisions are counted over a fixed 1,000-step horizon with termination
    on collision and disintegration switched off, so every policy flies the same number
    of steps (with termination on, a policy that crashes early would count fewer collisions).
    A drone that touches anything stops, as in training.

    '
- name: generalization
  title: 3. Swarm sizes and obstacle densities unseen in training
  question: 'Trained with 2 to 12 followers and 4 discs + 2 rectangles, how do the
    learned policies fare with 16 and 24 followers and with twice the obstacles, compared
    with Boids?

    '
  finding: '"Learned policies adapted to dynamic obstacles and varying swarm sizes"
    (section 7.2); training stopped at 15 drones at most (section 5.12).

    '
  factors:
    policy:
    - ppo
    - ppo_curriculum
    - boids
    swarm_size:
    - 4
    - 12
    - 16
    - 24
    density:
      trained: {}
      double:
        num_circle_obstacles: 8
        num_rect_obstacles: 4
  metrics:
  - cumulative_reward
  - episode_length
  - collisions
  - order
  - fragmentation
  analyses:
  - test: spearman
    metric: episode_length
    x: swarm_size
    by: policy
  - test: spearman
    metric: order
    x: swarm_size
    by: policy
  - test: anova2
    metric: episode_length
    factors:
    - policy
    - density
  - test: welch
    metric: episode_length
    factor: policy
    reference: ppo
    where:
      swarm_size: 24
  figures:
  - kind: lines
    metrics:
    - episode_length
    - order
    x: swarm_size
    hue: policy
  - kind: bars
    metrics:
    - episode_length
    - collisions
    x: policy
    hue: density
  notes: 'The four swarm-count features are divided by the number of follower slots
    (the document''s normalisation), so at 16 and 24 slots they read smaller than
    in training for the same count.

    '
