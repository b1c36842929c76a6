# IPPO on foraging-v0: the same trainer with a critic on the local observation (no global state).
# Known to learn: see benchmarks/bench_learning.py and the README for the measured result.
env: foraging-v0
env_config: {}            # any foraging-v0 config or param, e.g. num_agents: 32
algo:
  num_envs: 32            # 32 envs x 16 agents = 512 sequences per rollout
  rollout_len: 40         # steps per env per update (4 chunks of 10)
  chunk_len: 10           # BPTT length of the GRU (MAPPO reference)
  total_env_steps: 1024000  # 800 updates; ~6 min on a 2-core CPU
  epochs: 4               # reference 5-15; 4 keeps training >= 50k agent-steps/s on 2 cores
  num_minibatches: 1      # one large batch (reference)
  actor_lr: 0.0005
  critic_lr: 0.0005
  clip_eps: 0.2
  ent_coef: 0.03          # entropy bonus 0.03 -> 0.01 over the first half (issue 20): at a constant
  ent_schedule: linear    # 0.01, 4 of 10 seeds collapsed to turning in place by update 50, the per-
  ent_coef_final: 0.01    # contact collision penalty making 'stand still' a local optimum before
  ent_anneal_fraction: 0.5  # any agent found food (docs/results/foraging_seeds/)
  max_grad_norm: 10.0
  hidden: 32              # GRU/MLP width; 64 halves the speed on CPU
  layer_norm: false       # observations are already on a unit scale; LayerNorm's backward is slow on CPU
  recurrent: true
  critic: local           # IPPO
run:
  seed: 0
  log_every: 10
  eval_every: 100
  eval_episodes: 16
  checkpoint_every: 100
