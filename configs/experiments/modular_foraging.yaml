# The modular dynamic foraging document's study (seeds/001) on stigmax's boxes-v0: 8 e-puck-like
# robots in a 3 x 3 m arena, 10 light-emitting boxes (2 of them big: two robots must grip them
# together), a nest of radius 0.2 m. A finite-state machine per robot (Searching -> Gripping ->
# Waiting -> Transporting -> Release -> Searching) hands the wheels to a searching module while it
# looks for light and to a transporting module while it carries; gripping, waiting and release
# are scripted (stigmax.scenarios.boxes.baselines.BoxesFSM).
#
# MODULES. Searching: PPO (trained on the search sub-task with eq. 1-2), PSO (eq. 8-9, the swarm
# sharing its best light reading) or a scripted light-seeker. Transporting: PPO (trained on the
# transport sub-task with eq. 3-7) or a scripted nest-seeker. The document compares PPO-PPO with
# PSO-PPO; the full 3 x 2 crossing of the modules says which module makes the difference. Beyond
# the document: an end-to-end MAPPO policy (no FSM) and a random swarm.
#
# METRICS (the document's table 2 and eq. 10): items retrieved N, time to collect all items
# delta T (s), average path per robot P_N (m) and efficiency E = N / (delta T * P_N). An episode
# that has not collected every item by 480 s counts its elapsed time as delta T. The document's
# values: PPO-PPO 88.1 s, 6.31 m, E = 18e-3; PSO-PPO 320.1 s, 14.21 m, E = 2.19e-3.
#
# The document reports one run of each controller; this file plays 16 episodes per cell and
# trains every learned module with 3 seeds (controller seed k uses seed k of each module).
name: modular_foraging
description: >
  Eight e-puck-like robots search a 3 x 3 m arena for ten light-emitting boxes (two big ones
  need two robots) and bring them to a nest. A finite-state machine hands the wheels to a
  searching module (PPO, PSO or scripted) and a transporting module (PPO or scripted); an
  end-to-end MAPPO policy and a random swarm are the references. Static and moving boxes,
  small-only and mixed sizes.
source: seeds/001_5746804576fe4e71.txt
env: boxes-v0
env_config: {moving_boxes: false, num_big_boxes: 2}   # the defaults, written out so study 2 shares its static mixed cells
seed: 0
episodes: 16
alpha: 0.05

training:
  ppo_search:
    config: configs/train/boxes_search_ppo.yaml
    seeds: [0, 1, 2]
    factors: {search: ppo, transport: none}
  ppo_transport:
    config: configs/train/boxes_transport_ppo.yaml
    seeds: [0, 1, 2]
    factors: {search: none, transport: ppo}
  e2e_mappo:
    config: configs/train/boxes_e2e_mappo.yaml
    seeds: [0, 1, 2]
    factors: {search: end-to-end, transport: end-to-end}

controllers:
  ppo_ppo:
    policy: boxes_fsm
    modules: {search: ppo_search, transport: ppo_transport}
    factors: {search: ppo, transport: ppo}
    description: the document's PPO-PPO
  pso_ppo:
    policy: boxes_fsm
    modules: {search: boxes_search_pso, transport: ppo_transport}
    factors: {search: pso, transport: ppo}
    description: the document's PSO-PPO
  scripted_ppo:
    policy: boxes_fsm
    modules: {search: boxes_search_scripted, transport: ppo_transport}
    factors: {search: scripted, transport: ppo}
  ppo_scripted:
    policy: boxes_fsm
    modules: {search: ppo_search, transport: boxes_transport_scripted}
    factors: {search: ppo, transport: scripted}
  pso_scripted:
    policy: boxes_fsm
    modules: {search: boxes_search_pso, transport: boxes_transport_scripted}
    factors: {search: pso, transport: scripted}
  scripted_scripted:
    policy: boxes_fsm
    modules: {search: boxes_search_scripted, transport: boxes_transport_scripted}
    factors: {search: scripted, transport: scripted}

training_report:
  eval_metric: eval/return

quick:
  episodes: 4
  training_seeds: [0]
  training_set: {algo.total_env_steps: 40960}

studies:
  - name: controllers
    title: "1. PPO-PPO vs PSO-PPO, every module pairing, end-to-end and random"
    question: >
      Which controller collects the ten boxes (two big) fastest and most efficiently, and which
      module, searching or transporting, makes the difference?
    finding: >
      Table 2 and eq. 10: PPO-PPO collects all 10 items in 88.1 s with an average path of 6.31 m
      (E = 18e-3); PSO-PPO needs 320.1 s and 14.21 m (E = 2.19e-3). PPO retrieves items faster
      and with shorter paths; PSO converges to local optima.
    factors:
      policy: [ppo_ppo, pso_ppo, scripted_ppo, ppo_scripted, pso_scripted, scripted_scripted, e2e_mappo, random]
    metrics: [completion_time, efficiency, path_length, items_delivered, all_delivered, drops, collisions]
    analyses:
      - {test: anova1, metric: completion_time, factor: policy, where: {policy: [ppo_ppo, pso_ppo, scripted_ppo, ppo_scripted, pso_scripted, scripted_scripted, e2e_mappo]}, expect: significant, why: "random never finishes: left out so the test compares controllers that work"}
      - test: welch
        metric: completion_time
        factor: policy
        reference: ppo_ppo
        expect: {pso_ppo: higher}
      - test: welch
        metric: efficiency
        factor: policy
        reference: ppo_ppo
        expect: {pso_ppo: lower, random: lower}
      - test: welch
        metric: path_length
        factor: policy
        reference: ppo_ppo
        expect: {pso_ppo: higher}
      - test: anova2
        metric: completion_time
        factors: [search, transport]
        where: {policy: [ppo_ppo, pso_ppo, scripted_ppo, ppo_scripted, pso_scripted, scripted_scripted]}
        expect: {search: significant}
        why: "the 3 x 2 crossing of the FSM's modules: which module choice moves the collection time"
      - {test: welch, metric: completion_time, factor: policy, reference: e2e_mappo}
      - {test: iqm, metric: efficiency, factor: policy}
    figures:
      - {kind: bars, metrics: [completion_time, path_length, efficiency], x: policy}
      - {kind: cumulative, prefix: time_item, hue: policy, xlabel: "time (s)", ylabel: "items retrieved"}
      # One panel per training: their rewards are on different scales (eq. 1-2 per step, eq. 3-7, deliveries).
      - {kind: training, trainings: [ppo_search], metric: episode/return}
      - {kind: training, trainings: [ppo_transport], metric: episode/return}
      - {kind: training, trainings: [e2e_mappo], metric: episode/items_delivered}

  - name: dynamic
    title: "2. Moving boxes and box sizes"
    question: >
      Does PPO-PPO keep its lead over PSO-PPO when the boxes wander until gripped, and with small
      boxes only or a mix of small and big?
    finding: >
      Section 4.2 (figures 5-6, two moving boxes, described in words): the PSO swarm clusters on
      one moving box; the RL swarm spreads out, follows both boxes and takes less time to locate
      them ("a better response to changes in the target's movement").
    factors:
      policy: [ppo_ppo, pso_ppo, scripted_scripted, e2e_mappo]
      boxes:
        static: {moving_boxes: false}
        moving: {moving_boxes: true}
      sizes:
        small only: {num_big_boxes: 0}
        mixed: {num_big_boxes: 2}
    metrics: [completion_time, efficiency, path_length, items_delivered, drops]
    analyses:
      - test: anova2
        metric: completion_time
        factors: [policy, boxes]
        where: {policy: [ppo_ppo, pso_ppo]}
        expect: {policy: significant}
      - test: welch
        metric: completion_time
        factor: policy
        reference: ppo_ppo
        where: {boxes: moving}
        expect: {pso_ppo: higher}
      - test: welch
        metric: completion_time
        factor: policy
        reference: ppo_ppo
        where: {boxes: static, sizes: small only}
        expect: {pso_ppo: higher}
      - test: welch
        metric: completion_time
        factor: boxes
        reference: static
        where: {policy: ppo_ppo}
      - test: welch
        metric: completion_time
        factor: sizes
        reference: small only
        where: {policy: ppo_ppo}
    figures:
      - {kind: bars, metrics: [completion_time, efficiency], x: policy, hue: boxes}
      - {kind: bars, metrics: [completion_time, efficiency], x: policy, hue: sizes}

  - name: search_module
    title: "3. The searching modules on their own sub-task"
    question: How often is a robot at a box (a front reading above FindThreshold) with each searching module?
    finding: The document trains its PPO searcher with eq. 1-2 and reports no sub-task numbers.
    factors:
      policy: [ppo_search, boxes_search_pso, boxes_search_scripted, random]
    fixed: {task: search, min_boxes: 1, max_steps: 500}
    metrics: [found_rate, path_length, collisions]
    analyses:
      - {test: anova1, metric: found_rate, factor: policy, expect: significant}
      - test: welch
        metric: found_rate
        factor: policy
        reference: ppo_search
        expect: {random: lower}
    figures:
      - {kind: bars, metrics: [found_rate], x: policy}

  - name: transport_module
    title: "4. The transporting modules on their own sub-task"
    question: How many boxes does each transporting module bring home in 16 s, and how often does a pair lose its big box?
    finding: The document trains its PPO transporter with eq. 3-7 and reports no sub-task numbers.
    factors:
      policy: [ppo_transport, boxes_transport_scripted, random]
    fixed: {task: transport, max_steps: 500}
    metrics: [items_delivered, drops, collisions]
    analyses:
      - {test: anova1, metric: items_delivered, factor: policy, expect: significant}
      - test: welch
        metric: items_delivered
        factor: policy
        reference: ppo_transport
        expect: {random: lower}
      - {test: welch, metric: drops, factor: policy, reference: ppo_transport}
    figures:
      - {kind: bars, metrics: [items_delivered, drops], x: policy}
