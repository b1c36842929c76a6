# The main job (`stigmax demo`, `make demo`): train the foraging preset once, then compare it with the
# scripted swarms on the same episodes, with and without the pheromone field. ~10 min on a 2-core CPU.
name: demo
description: >
  The learned swarm (recurrent MAPPO, centralized critic, foraging preset) against the rule-based ant
  swarm and a random swarm on foraging-v0, and what each loses when the pheromone field is switched off.
source: seeds/000_03730971dd1fa15f.txt
env: foraging-v0
seed: 0
episodes: 32

training:
  mappo:
    config: configs/train/foraging.yaml
    seeds: [0]
    factors: {train_pheromone: on}

studies:
  - name: policies
    title: Learned vs rule-based vs random
    question: Does the trained swarm deliver more food than the scripted ones?
    finding: MAPPO outperforms the rule-based (Welch p = 0.0123) and random (p = 0.0012) policies.
    factors:
      policy: [mappo, rules, random]
    metrics: [food_delivered, pickups, deliveries_per_pickup, coverage, collisions]
    analyses:
      - {test: anova1, metric: food_delivered, factor: policy, expect: significant}
      - {test: welch, metric: food_delivered, factor: policy, reference: mappo, expect: {rules: lower, random: lower}}
    figures:
      - {kind: bars, metrics: [food_delivered, deliveries_per_pickup, coverage], x: policy}
      - {kind: training, trainings: [mappo], metric: eval/food_delivered}

  - name: pheromone
    title: The pheromone field on and off
    question: How much of each swarm's foraging rests on the pheromone field?
    finding: Pheromone-enabled swarms outperform non-pheromone swarms (paired Wilcoxon, p = 2.34e-4).
    factors:
      policy: [mappo, rules]
      pheromone: [on, off]
    metrics: [food_delivered, coverage]
    analyses:
      - {test: wilcoxon, metric: food_delivered, factor: pheromone, a: on, b: off, where: {policy: mappo}, expect: higher}
      - {test: wilcoxon, metric: food_delivered, factor: pheromone, a: on, b: off, where: {policy: rules}, expect: higher}
      - {test: anova2, metric: food_delivered, factors: [policy, pheromone]}
    figures:
      - {kind: bars, metrics: [food_delivered], x: policy, hue: pheromone}
      - {kind: paired, metric: food_delivered, factor: pheromone, a: on, b: off, where: {policy: mappo}}
