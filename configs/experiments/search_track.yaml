# The search-and-track document's study (seeds/002) on stigmax's search-track-v0: does a stigmergic
# potential field (SPF) built from each drone's own maps speed up or improve IPPO, with 1, 2 and 4
# drones (the document's table 3 and 4), and what do 8 and 16 drones and a centralized critic add?
#
# SCALE. The document's world is 32 x 32 (target sensor 3, ally sensor 5, comm radius 10). On a
# 2-core CPU a draft of the document's convolutional IPPO trained at ~60 env steps/s there (4 drones), so
# 20 runs of the document's 1e5-1e6 steps do not fit a working day. This file runs the same world
# at half the linear scale: a 16 x 16 grid with every radius halved (target 1.5, ally 2.5, comm 5,
# SPF radii 3, spawn 1); time constants (map decay and eq. 1's tau = 50) and speeds (one cell per
# step, targets half that) are the document's. 102,400 env steps per run. To run the document's
# scale instead (a GPU, or a long night):
#   stigmax experiment configs/experiments/search_track.yaml --set env_config.grid_size=32 \
#     --set env_config.target_sensor_radius=3 ... --set train.env_config.grid_size=32 ...
# (every key of the half-scale block below, in env_config and train.env_config).
#
# EVALUATION. Every cell runs with spf_mode "obs": the SPF is computed and in the observation, and
# the no-SPF policies read the five maps, which come first (search-track-v0's observation_prefixes),
# so all three cases play the same episodes. The metric is the document's, eq. 1 at the base
# (`base_reward`, mean per step; the document's episode sums are 500 x this). Trained policies
# sample their actions at evaluation, as in training (`deterministic: false`): after 1e5 steps
# their categorical is still broad, and its argmax is degenerate (a 60k-step pilot scored 0.013
# greedy against 0.5 sampled).
name: search_track
description: >
  Drones on a grid search for three random-walking targets and relay what they see to a base over
  a 5-cell radio (half the document's scale); each drone keeps five decaying maps merged by
  element-wise maximum with every node in range. IPPO with the document's convolutional networks
  and PPO settings, with the SPF in the observation and the reward, in the observation only, or
  not at all, for 1, 2 and 4 drones; MAPPO (centralized critic) for 4; scripted random, greedy and
  sweep baselines; trained 4-drone policies flown by 8 and 16 drones.
source: seeds/002_04141a8596298d7d.txt
env: search-track-v0
env_config:
  grid_size: 16
  target_sensor_radius: 1.5
  ally_sensor_radius: 2.5
  comm_radius: 5
  spf_target_radius: 3
  spf_overlap_radius: 3
  spf_kernel_radius: 5
  spawn_radius: 1
  spf_mode: obs
seed: 0
episodes: 16
alpha: 0.05

training:
  ippo_spf_reward_1:
    config: configs/train/search_track_ippo.yaml
    set: {<<: &half {env_config.grid_size: 16, env_config.target_sensor_radius: 1.5, env_config.ally_sensor_radius: 2.5, env_config.comm_radius: 5, env_config.spf_target_radius: 3, env_config.spf_overlap_radius: 3, env_config.spf_kernel_radius: 5, env_config.spawn_radius: 1, algo.total_env_steps: 102400}, env_config.spf_mode: obs_reward, env_config.num_agents: 1}
    seeds: [0, 1]
    factors: {spf: "obs+reward", critic: ippo, drones: 1}
    deterministic: false
    threshold: 0.21
  ippo_spf_obs_1:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: obs, env_config.num_agents: 1}
    seeds: [0, 1]
    factors: {spf: "obs", critic: ippo, drones: 1}
    deterministic: false
    threshold: 0.21
  ippo_no_spf_1:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: none, env_config.num_agents: 1}
    seeds: [0, 1]
    factors: {spf: "none", critic: ippo, drones: 1}
    deterministic: false
    threshold: 0.21
  ippo_spf_reward_2:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: obs_reward, env_config.num_agents: 2}
    seeds: [0, 1]
    factors: {spf: "obs+reward", critic: ippo, drones: 2}
    deterministic: false
    threshold: 0.35
  ippo_spf_obs_2:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: obs, env_config.num_agents: 2}
    seeds: [0, 1]
    factors: {spf: "obs", critic: ippo, drones: 2}
    deterministic: false
    threshold: 0.35
  ippo_no_spf_2:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: none, env_config.num_agents: 2}
    seeds: [0, 1]
    factors: {spf: "none", critic: ippo, drones: 2}
    deterministic: false
    threshold: 0.35
  ippo_spf_reward_4:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: obs_reward, env_config.num_agents: 4}
    seeds: [0, 1]
    factors: {spf: "obs+reward", critic: ippo, drones: 4}
    deterministic: false
    threshold: 0.52
  ippo_spf_obs_4:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: obs, env_config.num_agents: 4}
    seeds: [0, 1]
    factors: {spf: "obs", critic: ippo, drones: 4}
    deterministic: false
    threshold: 0.52
  ippo_no_spf_4:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: none, env_config.num_agents: 4}
    seeds: [0, 1]
    factors: {spf: "none", critic: ippo, drones: 4}
    deterministic: false
    threshold: 0.52
  mappo_no_spf_4:
    config: configs/train/search_track_ippo.yaml
    set: {<<: *half, env_config.spf_mode: none, env_config.num_agents: 4, algo.critic: centralized}
    seeds: [0, 1]
    factors: {spf: "none", critic: mappo, drones: 4}
    deterministic: false
    threshold: 0.52

training_report:
  eval_metric: eval/base_reward
  threshold_metric: episode/base_reward

quick:
  episodes: 2
  training_seeds: [0]
  training_set: {algo.total_env_steps: 2048}
  levels:
    swarm_size: [4, 8]

studies:
  - name: drones_1
    title: "1. 1 drone: SPF in observation and reward vs observation only vs none"
    question: >
      With 1 drone, does the SPF raise the final evaluation reward at the base (eq. 1),
      and how do the learned swarms compare with the scripted random, greedy and sweep baselines?
    finding: >
      For one and two drones the SPF helps: the text says 'the SPF appears to provide a measure of improvement, both with the inclusion in the reward and just the observation vector'. Its own table 3 reads the other way: final evaluation reward 30.7 (obs + reward), 33.2 (obs), 44.8 (none) for 1 drone; steps to threshold (table 4) 330k, 275k, 260k.
    factors:
      policy: [ippo_spf_reward_1, ippo_spf_obs_1, ippo_no_spf_1, random, search_greedy, search_sweep]
    fixed: {num_agents: 1}
    metrics: [base_reward, drone_reward, coverage, base_known_targets, relay_fraction, relay_chains, detections]
    analyses:
      - test: welch
        metric: base_reward
        factor: policy
        reference: ippo_no_spf_1
        where: {policy: [ippo_spf_reward_1, ippo_spf_obs_1, ippo_no_spf_1]}
        expect: {ippo_spf_reward_1: higher, ippo_spf_obs_1: higher}
      - test: welch
        metric: base_reward
        factor: policy
        reference: ippo_no_spf_1
        where: {policy: [ippo_no_spf_1, random, search_greedy, search_sweep]}
        why: "learned (no SPF) against each scripted baseline, Welch with Holm: the floor and the bar"
      - {test: iqm, metric: base_reward, factor: policy}
    figures:
      - {kind: bars, metrics: [base_reward, coverage, relay_fraction], x: policy}
      - {kind: training, trainings: [ippo_spf_reward_1, ippo_spf_obs_1, ippo_no_spf_1], metric: episode/base_reward}
  - name: drones_2
    title: "2. 2 drones: SPF in observation and reward vs observation only vs none"
    question: >
      With 2 drones, does the SPF raise the final evaluation reward at the base (eq. 1),
      and how do the learned swarms compare with the scripted random, greedy and sweep baselines?
    finding: >
      Same claim as for one drone; table 3: 138.3, 141.2, 149.4 (none highest again); table 4: 330k, 250k, 200k.
    factors:
      policy: [ippo_spf_reward_2, ippo_spf_obs_2, ippo_no_spf_2, random, search_greedy, search_sweep]
    fixed: {num_agents: 2}
    metrics: [base_reward, drone_reward, coverage, base_known_targets, relay_fraction, relay_chains, detections]
    analyses:
      - test: welch
        metric: base_reward
        factor: policy
        reference: ippo_no_spf_2
        where: {policy: [ippo_spf_reward_2, ippo_spf_obs_2, ippo_no_spf_2]}
        expect: {ippo_spf_reward_2: higher, ippo_spf_obs_2: higher}
      - test: welch
        metric: base_reward
        factor: policy
        reference: ippo_no_spf_2
        where: {policy: [ippo_no_spf_2, random, search_greedy, search_sweep]}
        why: "learned (no SPF) against each scripted baseline, Welch with Holm: the floor and the bar"
      - {test: iqm, metric: base_reward, factor: policy}
    figures:
      - {kind: bars, metrics: [base_reward, coverage, relay_fraction], x: policy}
      - {kind: training, trainings: [ippo_spf_reward_2, ippo_spf_obs_2, ippo_no_spf_2], metric: episode/base_reward}
  - name: drones_4
    title: "3. 4 drones: SPF in observation and reward vs observation only vs none"
    question: >
      With 4 drones, does the SPF raise the final evaluation reward at the base (eq. 1),
      and how do the learned swarms compare with the scripted random, greedy and sweep baselines?
    finding: >
      With four drones the SPF makes no difference: 'the results are nearly identical' (table 3: 398.9, 395.4, 399.2), and it slowed training (table 4: 60k, 75k, 140k steps; the no-SPF run was the slowest in that table, against the text).
    factors:
      policy: [ippo_spf_reward_4, ippo_spf_obs_4, ippo_no_spf_4, mappo_no_spf_4, random, search_greedy, search_sweep]
    fixed: {num_agents: 4}
    metrics: [base_reward, drone_reward, coverage, base_known_targets, relay_fraction, relay_chains, detections]
    analyses:
      - test: welch
        metric: base_reward
        factor: policy
        reference: ippo_no_spf_4
        where: {policy: [ippo_spf_reward_4, ippo_spf_obs_4, ippo_no_spf_4]}
        expect: {ippo_spf_reward_4: same, ippo_spf_obs_4: same}
      - test: welch
        metric: base_reward
        factor: policy
        reference: ippo_no_spf_4
        where: {policy: [ippo_no_spf_4, random, search_greedy, search_sweep]}
        why: "learned (no SPF) against each scripted baseline, Welch with Holm: the floor and the bar"
      - {test: iqm, metric: base_reward, factor: policy}
      - test: welch
        metric: base_reward
        factor: policy
        reference: ippo_no_spf_4
        where: {policy: [ippo_no_spf_4, mappo_no_spf_4]}
        why: "the centralized critic the document expected to help ('would have likely improved performance')"
        expect: {mappo_no_spf_4: higher}
    figures:
      - {kind: bars, metrics: [base_reward, coverage, relay_fraction], x: policy}
      - {kind: training, trainings: [ippo_spf_reward_4, ippo_spf_obs_4, ippo_no_spf_4, mappo_no_spf_4], metric: episode/base_reward}
  - name: swarm_size
    title: "4. Beyond the document: 4, 8 and 16 drones"
    question: >
      Flown by 8 and 16 drones (unseen in training: the observation does not depend on the swarm
      size), do the 4-drone policies keep their edge, and do relay chains (detections reaching the
      base over two or more hops) become more common as the swarm grows?
    finding: >
      "If enough agents were included in the simulation, they would form a chain to a target's
      location to facilitate the transfer of data to the control node" (section 5.2; 8 and 16
      drones were not run).
    factors:
      policy: [ippo_spf_reward_4, ippo_no_spf_4, mappo_no_spf_4, random, search_greedy, search_sweep]
      swarm_size: [4, 8, 16]
    metrics: [base_reward, relay_fraction, relay_chains, coverage, base_known_targets]
    analyses:
      - test: spearman
        metric: relay_fraction
        x: swarm_size
        where: {policy: [ippo_spf_reward_4, ippo_no_spf_4, mappo_no_spf_4]}
        expect: positive
      - {test: anova2, metric: base_reward, factors: [policy, swarm_size]}
    figures:
      - {kind: lines, metric: base_reward, x: swarm_size, hue: policy}
      - {kind: lines, metric: relay_fraction, x: swarm_size, hue: policy}
    notes: >
      Relay chains count base updates (a fresher detection of a target reaching the base) that
      arrived over two or more hops, i.e. through at least one relaying drone; relay_fraction is
      their share of all base updates. The 8- and 16-drone cells are zero-shot for the learned
      policies, which trained with 4.

