name: stigmergic_foraging
description: 'Does stigmergic communication make decentralized swarms better, and
  does the advantage grow with swarm size? The studies of the stigmergic foraging
  document, rerun on stigmax''s foraging-v0 with recurrent MAPPO (centralized critic),
  the rule-based ant swarm and a random swarm.

  '
source: seeds/000_03730971dd1fa15f.txt
env: foraging-v0
env_config:
  items_per_source: 60
seed: 0
episodes: 20
alpha: 0.05
training:
  mappo:
    config: configs/train/foraging.yaml
    seeds:
    - 0
    - 1
    - 2
    factors:
      train_pheromone: true
      curriculum: false
  mappo_no_pheromone:
    config: configs/train/foraging.yaml
    set:
      env_config.pheromone_enabled: false
    seeds:
    - 0
    - 1
    - 2
    factors:
      train_pheromone: false
      curriculum: false
  mappo_curriculum:
    config: configs/train/foraging_curriculum.yaml
    seeds:
    - 0
    - 1
    - 2
    factors:
      train_pheromone: true
      curriculum: true
studies:
- name: policies
  title: 1. Learned vs rule-based vs random
  question: Does the learned (recurrent MAPPO) swarm deliver more food than the rule-based
    and random swarms?
  finding: "One-way ANOVA F(2,57) = 9.345, p < 0.001, \u03B7\xB2 = 0.247; post-hoc\
    \ Welch: MAPPO beats the rule-based policy (p = 0.0123) and random (p = 0.0012);\
    \ MAPPO has the highest deliveries per pickup.\n"
  factors:
    policy:
    - mappo
    - rules
    - random
  metrics:
  - food_delivered
  - pickups
  - deliveries_per_pickup
  analyses:
  - test: anova1
    metric: food_delivered
    factor: policy
    expect: significant
  - test: welch
    metric: food_delivered
    factor: policy
    reference: mappo
    expect:
      rules: lower
      random: lower
  - test: welch
    metric: deliveries_per_pickup
    factor: policy
    reference: mappo
    expect:
      rules: lower
  - test: iqm
    metric: food_delivered
    factor: policy
  - test: welch
    metric: food_delivered
    factor: policy
    reference: mappo
    where:
      train_seed:
      - 0
      - 1
    expect:
      rules: lower
      random: lower
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  - test: welch
    metric: deliveries_per_pickup
    factor: policy
    reference: mappo
    where:
      train_seed:
      - 0
      - 1
    expect:
      rules: lower
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  figures:
  - kind: bars
    metrics:
    - food_delivered
    - pickups
    - deliveries_per_pickup
    x: policy
- name: pheromone_by_size
  title: 2. Pheromone vs no pheromone across swarm sizes
  question: Does the pheromone field raise food delivered, and does its advantage
    grow with swarm size?
  finding: 'Two-way ANOVA: pheromone condition highly significant (p < 1e-4), interaction
    not significant; without pheromone swarms stay near zero at every size; Spearman
    between swarm size and food delivered significant (p = 0.00369).

    '
  factors:
    policy:
    - mappo
    swarm_size:
    - 5
    - 10
    - 20
    - 30
    - 50
    pheromone:
    - true
    - false
  metrics:
  - food_delivered
  - coverage
  analyses:
  - test: anova2
    metric: food_delivered
    factors:
    - pheromone
    - swarm_size
    expect:
      pheromone: significant
      pheromone:swarm_size: not significant
  - test: spearman
    metric: food_delivered
    x: swarm_size
    by: pheromone
    expect: positive
  - test: anova2
    metric: food_delivered
    factors:
    - pheromone
    - swarm_size
    where:
      train_seed:
      - 0
      - 1
    expect:
      pheromone: significant
      pheromone:swarm_size: not significant
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  figures:
  - kind: lines
    metrics:
    - food_delivered
    x: swarm_size
    hue: pheromone
- name: paired_30
  title: 3. Paired pheromone comparison at 30 agents
  question: Over matched episodes (same key), how much does the pheromone add at 30
    agents?
  finding: "Paired Wilcoxon signed-rank on 50 matched 30-agent episodes: pheromone\
    \ better, mean \u0394 = 2.66, p = 2.34e-4; 23 positive differences, none negative.\n"
  factors:
    policy:
    - mappo
    swarm_size:
    - 30
    pheromone:
    - true
    - false
  metrics:
  - food_delivered
  analyses:
  - test: wilcoxon
    metric: food_delivered
    factor: pheromone
    a: true
    b: false
    expect: higher
  figures:
  - kind: paired
    metric: food_delivered
    factor: pheromone
    a: true
    b: false
- name: robustness
  title: '4. Robustness: sensor noise, agent loss, obstacle density'
  question: How do food delivered and exploration coverage change under stress?
  finding: "Food delivered: no significant difference across conditions (F(3,76) =\
    \ 1.122, p = 0.345, \u03B7\xB2 = 0.042). Coverage: significant (F(3,76) = 6.719,\
    \ p < 0.001, \u03B7\xB2 = 0.210), reduced under agent loss (p < 0.001, d = 1.332)\
    \ and more obstacles (p = 0.019, d = 0.773), not by sensor noise.\n"
  factors:
    policy:
    - mappo
    condition:
      nominal: {}
      sensor noise:
        sensor_noise: 0.1
      agent loss:
        agent_loss: 0.25
      obstacles:
        num_circle_obstacles: 6
        num_rect_obstacles: 3
  metrics:
  - food_delivered
  - coverage
  analyses:
  - test: anova1
    metric: food_delivered
    factor: condition
    expect: not significant
  - test: anova1
    metric: coverage
    factor: condition
    expect: significant
  - test: welch
    metric: coverage
    factor: condition
    reference: nominal
    expect:
      agent loss: lower
      obstacles: lower
      sensor noise: same
  - test: welch
    metric: food_delivered
    factor: condition
    reference: nominal
  - test: iqm
    metric: food_delivered
    factor: condition
  - test: anova1
    metric: food_delivered
    factor: condition
    where:
      train_seed:
      - 0
      - 1
    expect: not significant
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  - test: anova1
    metric: coverage
    factor: condition
    where:
      train_seed:
      - 0
      - 1
    expect: significant
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  - test: welch
    metric: coverage
    factor: condition
    reference: nominal
    where:
      train_seed:
      - 0
      - 1
    expect:
      agent loss: lower
      obstacles: lower
      sensor noise: same
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  figures:
  - kind: bars
    metrics:
    - food_delivered
    - coverage
    x: condition
  notes: "The document does not give its stress levels; these are ours: sensor noise\
    \ \u03C3 = 0.1 on every sensed feature (they lie in [0, 1]), a quarter of the\
    \ agents lost at random times, and the obstacle slots filled (6 discs + 3 walls\
    \ instead of 3 + 1).\n"
- name: scalability
  title: '5. Scalability: food and coverage vs swarm size'
  question: Do food delivered and exploration coverage rise monotonically with swarm
    size?
  finding: "Spearman \u03C1 = 0.611 (p < 0.001) for food delivered and \u03C1 = 0.953\
    \ (p < 0.001) for coverage."
  factors:
    policy:
    - mappo
    swarm_size:
    - 5
    - 10
    - 20
    - 30
    - 50
    pheromone:
    - true
  metrics:
  - food_delivered
  - coverage
  analyses:
  - test: spearman
    metric: food_delivered
    x: swarm_size
    expect: positive
  - test: spearman
    metric: coverage
    x: swarm_size
    expect: positive
  figures:
  - kind: lines
    metrics:
    - food_delivered
    - coverage
    x: swarm_size
- name: training_benefit
  title: '6. Training benefit: trained with pheromone, evaluated with and without'
  question: 'Does a swarm trained with the pheromone still forage when the field is
    switched off, and does training with it help even then?

    '
  finding: 'When agents are trained with pheromone, disabling it at evaluation does
    not significantly reduce performance, which the document reads as a training benefit
    of the pheromone.

    '
  factors:
    policy:
    - mappo
    - mappo_no_pheromone
    pheromone:
    - true
    - false
  metrics:
  - food_delivered
  - coverage
  analyses:
  - test: welch
    metric: food_delivered
    factor: pheromone
    reference: true
    where:
      policy: mappo
    expect:
      false: same
  - test: welch
    metric: food_delivered
    factor: policy
    reference: mappo
    where:
      pheromone: false
    expect:
      mappo_no_pheromone: lower
  - test: anova2
    metric: food_delivered
    factors:
    - train_pheromone
    - pheromone
  - test: iqm
    metric: food_delivered
    factor: policy
    where:
      pheromone: false
  - test: welch
    metric: food_delivered
    factor: pheromone
    reference: true
    where:
      policy: mappo
      train_seed:
      - 0
      - 1
    expect:
      false: same
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  - test: welch
    metric: food_delivered
    factor: policy
    reference: mappo
    where:
      pheromone: false
      train_seed:
      - 0
      - 1
    expect:
      mappo_no_pheromone: lower
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  figures:
  - kind: bars
    metrics:
    - food_delivered
    x: policy
    hue: pheromone
- name: curriculum
  title: 7. Curriculum vs direct training
  question: Does the 17-stage, 3-phase curriculum train a better swarm than training
    on the full task directly?
  finding: "The curriculum-trained model significantly outperformed the older direct\
    \ configuration (paired Wilcoxon, n = 20, mean \u0394 = 1.25, p = 0.0019); the\
    \ older model picked up food but did not complete the foraging loop.\n"
  factors:
    policy:
    - mappo_curriculum
    - mappo
  metrics:
  - food_delivered
  - pickups
  - deliveries_per_pickup
  analyses:
  - test: wilcoxon
    metric: food_delivered
    factor: policy
    a: mappo_curriculum
    b: mappo
    expect: higher
  - test: welch
    metric: food_delivered
    factor: policy
    reference: mappo_curriculum
    expect:
      mappo: lower
  - test: iqm
    metric: food_delivered
    factor: policy
  - test: wilcoxon
    metric: food_delivered
    factor: policy
    a: mappo_curriculum
    b: mappo
    where:
      train_seed:
      - 0
      - 1
    expect: higher
    sensitivity: 'training seeds 0 and 1: seed 2 of both direct trainings collapsed
      to standing still, 0 items in every training evaluation'
  figures:
  - kind: bars
    metrics:
    - food_delivered
    - deliveries_per_pickup
    x: policy
  - kind: training
    trainings:
    - mappo_curriculum
    - mappo
    metric: eval/food_delivered
  notes: 'Budgets: the curriculum run takes 1.536 M environment steps over its three
    phases (the first two with fewer agents per arena), direct training 1.024 M steps
    on the full task, as in the presets.

    '
