name: urban
description: 'Twenty delivery robots in a city block with vehicles, pedestrians and
  radio shadowing: the hierarchical MAPPO (graph encoder) + DDPG (refinement) policy,
  its ablations and the document''s baselines, at 20, 50 and 100 robots and under
  packet loss and latency.

  '
source: seeds/004_14129df23a75f601.txt
env: urban-v0
env_config: {}
seed: 0
episodes: 16
alpha: 0.05
training:
  coarse_gcn:
    config: configs/train/urban_coarse_gcn.yaml
    seeds:
    - 0
    - 1
    - 2
    factors:
      coarse: mappo-gcn
      refine: none
  coarse_mlp:
    config: configs/train/urban_coarse_mlp.yaml
    seeds:
    - 0
    - 1
    - 2
    factors:
      coarse: mappo-mlp
      refine: none
  refine_ddpg:
    config: configs/train/urban_refine_ddpg.yaml
    seeds:
    - 0
    - 1
    - 2
    factors:
      coarse: scripted
      refine: ddpg
  single_ddpg:
    config: configs/train/urban_ddpg.yaml
    seeds:
    - 0
    - 1
    - 2
    factors:
      coarse: none
      refine: none
    env:
      comm_rounds: 0
controllers:
  mappo_gcn_ddpg:
    policy: urban_hier
    modules:
      coarse: coarse_gcn
      refine: refine_ddpg
    factors:
      coarse: mappo-gcn
      refine: ddpg
    env:
      comm_rounds: 3
    description: the document's MAPPO-GCN (coarse) + DDPG (refinement)
  mappo_gcn:
    policy: urban_hier
    modules:
      coarse: coarse_gcn
    factors:
      coarse: mappo-gcn
      refine: none
    env:
      comm_rounds: 3
    description: ablation without the DDPG refinement
  mappo_mlp_ddpg:
    policy: urban_hier
    modules:
      coarse: coarse_mlp
      refine: refine_ddpg
    factors:
      coarse: mappo-mlp
      refine: ddpg
    env:
      comm_rounds: 0
    description: ablation without the graph encoder
  mappo_mlp:
    policy: urban_hier
    modules:
      coarse: coarse_mlp
    factors:
      coarse: mappo-mlp
      refine: none
    env:
      comm_rounds: 0
    description: the document's MAPPO (no GCN) baseline
  nearest_ddpg:
    policy: urban_hier
    modules:
      coarse: urban_nearest_option
      refine: refine_ddpg
    factors:
      coarse: scripted
      refine: ddpg
    env:
      comm_rounds: 0
    description: the refinement on the scripted coarse command it was trained with
training_report:
  eval_metric: eval/return
studies:
- name: methods
  title: 1. The hierarchical policy, its ablations and the baselines (20 robots)
  question: 'Does MAPPO with the graph encoder and DDPG refinement complete more missions,
    with fewer collisions, more coverage and less energy than the rule-based, BDI,
    single-agent DDPG and MAPPO-without-GCN baselines? What do the graph encoder and
    the refinement each contribute?

    '
  finding: 'Table 5.2: MAPPO-GCN completes 91.2 % of missions (MAPPO-NoGCN 82.4, BDI
    68.7, rule-based 54.2, single-agent RL 48.9), with 0.4 collisions per mission
    (1.2, 3.5, 5.8, 4.2), coverage efficiency 73.5 % and energy 11.8 kWh; all differences
    but energy significant (p < 0.01). Section 5.3: removing the GCN cuts the reward
    by 22 % and raises collisions by 30 %; removing the DDPG refinement cuts coverage
    efficiency by 15 % and raises energy by 7 %.

    '
  factors:
    policy:
    - mappo_gcn_ddpg
    - mappo_gcn
    - mappo_mlp_ddpg
    - mappo_mlp
    - nearest_ddpg
    - single_ddpg
    - urban_planner
    - urban_bdi
    - urban_nearest
    - random
  metrics:
  - mission_complete
  - collisions
  - coverage
  - energy_per_robot
  - comm_bytes_per_robot_s
  - completion_time
  - waypoints_reached
  - robots_lost
  - collisions_vehicle
  - collisions_pedestrian
  - collisions_static
  - collisions_robot
  - return
  analyses:
  - test: welch
    metric: mission_complete
    factor: policy
    reference: mappo_gcn_ddpg
    expect:
      mappo_mlp: lower
      urban_bdi: lower
      urban_planner: lower
      single_ddpg: lower
    why: 'the document''s MCR ranking: MAPPO-GCN above every baseline'
  - test: welch
    metric: collisions
    factor: policy
    reference: mappo_gcn_ddpg
    expect:
      mappo_mlp: higher
      urban_bdi: higher
      urban_planner: higher
      single_ddpg: higher
  - test: welch
    metric: coverage
    factor: policy
    reference: mappo_gcn_ddpg
    expect:
      mappo_mlp: lower
      urban_bdi: lower
      urban_planner: lower
      single_ddpg: lower
  - test: welch
    metric: energy_per_robot
    factor: policy
    reference: mappo_gcn_ddpg
  - test: welch
    metric: waypoints_reached
    factor: policy
    reference: mappo_gcn_ddpg
  - test: welch
    metric: return
    factor: policy
    reference: mappo_gcn_ddpg
  - test: welch
    metric: return
    factor: policy
    reference: mappo_gcn_ddpg
    where:
      policy:
      - mappo_gcn_ddpg
      - mappo_mlp_ddpg
    expect:
      mappo_mlp_ddpg: lower
    why: 'section 5.3: without the GCN the reward drops by 22 %'
  - test: welch
    metric: collisions
    factor: policy
    reference: mappo_gcn_ddpg
    where:
      policy:
      - mappo_gcn_ddpg
      - mappo_mlp_ddpg
    expect:
      mappo_mlp_ddpg: higher
    why: 'section 5.3: without the GCN collisions rise by 30 %'
  - test: welch
    metric: coverage
    factor: policy
    reference: mappo_gcn_ddpg
    where:
      policy:
      - mappo_gcn_ddpg
      - mappo_gcn
    expect:
      mappo_gcn: lower
    why: 'section 5.3: without the refinement coverage efficiency drops by 15 %'
  - test: welch
    metric: energy_per_robot
    factor: policy
    reference: mappo_gcn_ddpg
    where:
      policy:
      - mappo_gcn_ddpg
      - mappo_gcn
    expect:
      mappo_gcn: higher
    why: 'section 5.3: without the refinement energy rises by 7 %'
  - test: anova2
    metric: collisions
    factors:
    - coarse
    - refine
    where:
      policy:
      - mappo_gcn_ddpg
      - mappo_gcn
      - mappo_mlp_ddpg
      - mappo_mlp
    why: 'the 2 x 2 ablation: graph encoder x refinement'
  - test: iqm
    metric: return
    factor: policy
  figures:
  - kind: bars
    metrics:
    - mission_complete
    - collisions
    - coverage
    x: policy
  - kind: bars
    metrics:
    - energy_per_robot
    - comm_bytes_per_robot_s
    - robots_lost
    x: policy
  - kind: training
    trainings:
    - coarse_gcn
    - coarse_mlp
    metric: episode/return
  - kind: training
    trainings:
    - refine_ddpg
    - single_ddpg
    metric: episode/return
- name: channel
  title: 2. Packet loss and latency
  question: 'Does the hierarchical policy keep completing missions when 10-30 % of
    the messages are lost or arrive 100-200 ms late, and do the baselines that read
    messages degrade more?

    '
  finding: 'Section 6.2: with up to 30 % packet loss and 200 ms latency MAPPO-GCN
    keeps its MCR above 80 %, while the baselines fall below 60 %.

    '
  factors:
    policy:
    - mappo_gcn_ddpg
    - mappo_gcn
    - mappo_mlp_ddpg
    - urban_planner
    - urban_bdi
    channel:
      ideal: {}
      loss 10%:
        packet_loss: 0.1
      loss 30%:
        packet_loss: 0.3
      latency 100 ms:
        latency_ms: 100
      latency 200 ms:
        latency_ms: 200
      loss 30% + 200 ms:
        packet_loss: 0.3
        latency_ms: 200
  metrics:
  - mission_complete
  - collisions
  - waypoints_reached
  - comm_recv_bytes_per_robot_s
  - return
  analyses:
  - test: anova2
    metric: return
    factors:
    - policy
    - channel
  - test: welch
    metric: return
    factor: channel
    reference: ideal
    where:
      policy: mappo_gcn_ddpg
  - test: welch
    metric: mission_complete
    factor: policy
    reference: mappo_gcn_ddpg
    where:
      channel: loss 30% + 200 ms
    expect:
      urban_planner: lower
      urban_bdi: lower
  figures:
  - kind: lines
    metrics:
    - mission_complete
    - return
    x: channel
    hue: policy
- name: sizes
  title: '3. Swarm size: 20, 50 and 100 robots'
  question: 'How do the policies trained with 20 robots do with 50 and 100 in the
    same block?

    '
  finding: 'Section 6.1: 100 robots incur a 1.8x slowdown on 8 A100 GPUs and the inference
    time per robot stays below 20 ms (no task metrics at other sizes are reported).

    '
  factors:
    policy:
    - mappo_gcn_ddpg
    - mappo_mlp_ddpg
    - single_ddpg
    - urban_planner
    - urban_bdi
    swarm_size:
    - 20
    - 50
    - 100
  metrics:
  - mission_complete
  - collisions
  - coverage
  - waypoints_reached
  - energy_per_robot
  - return
  analyses:
  - test: anova2
    metric: waypoints_reached
    factors:
    - policy
    - swarm_size
  - test: spearman
    metric: collisions
    x: swarm_size
    by: policy
  figures:
  - kind: lines
    metrics:
    - waypoints_reached
    - collisions
    x: swarm_size
    hue: policy
