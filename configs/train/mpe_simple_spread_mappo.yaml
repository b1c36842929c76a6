# Recurrent MAPPO on mpe-simple-spread-v0 (3 agents, 3 landmarks) with JaxMARL's published
# MAPPO-RNN settings (baselines/MAPPO/config/mappo_homogenous_rnn_mpe.yaml at JaxMARL c793d09),
# setting by setting. The validation against JaxMARL's own run is
# benchmarks/validate_mappo_mpe.py (docs/results/mpe_validation/).
env: mpe-simple-spread-v0
env_config: {}              # JaxMARL's MPE_simple_spread_v3 defaults (26-step episodes)
algo:
  num_envs: 16              # NUM_ENVS 16
  rollout_len: 128          # NUM_STEPS 128
  chunk_len: 128            # JaxMARL backpropagates through the whole 128-step rollout
  total_env_steps: 250000   # TOTAL_TIMESTEPS is 1e7; the validation budget (docs page)
  epochs: 4                 # UPDATE_EPOCHS 4
  num_minibatches: 4        # NUM_MINIBATCHES 4 (48 sequences -> 12 per minibatch, as JaxMARL)
  actor_lr: 0.002           # LR 2e-3, one LR for actor and critic
  critic_lr: 0.002
  anneal_lr: true           # ANNEAL_LR (JaxMARL steps it once per update, ours per minibatch)
  adam_eps: 1.0e-05         # Adam eps 1e-5
  max_grad_norm: 0.5        # MAX_GRAD_NORM 0.5, actor and critic clipped apart in both
  gamma: 0.99               # GAMMA
  gae_lambda: 0.95          # GAE_LAMBDA
  clip_eps: 0.2             # CLIP_EPS 0.2 (SCALE_CLIP_EPS false)
  value_clip: 0.2           # JaxMARL clips the value around the old one with CLIP_EPS
  huber_delta: 1.0e+06      # JaxMARL's value loss is 0.5 * squared error: no Huber branch
  ent_coef: 0.01            # ENT_COEF 0.01
  vf_coef: 0.5              # VF_COEF 0.5
  value_norm: false         # JaxMARL has no value normalisation. With our time-limit bootstrap this
                            # ends below JaxMARL; value_norm: true (our default) ends above it
                            # (docs/results/mpe_validation/report.md)
  hidden: 128               # FC_DIM_SIZE 128 and GRU_HIDDEN_DIM 128
  mlp_layers: 2             # JaxMARL: Dense 128 -> GRU -> Dense 128 -> head; ours puts both Dense
                            # layers before the GRU (no post-GRU layer exists here)
  activation: relu          # ACTIVATION "tanh" is unused: mappo_rnn_mpe.py hard-codes relu
  layer_norm: false         # JaxMARL has no LayerNorm
  recurrent: true
  critic: centralized       # JaxMARL: every agent's obs concatenated; ours: the same, own obs first
  # No counterpart: JaxMARL treats the time limit as terminal (no bootstrap) and normalises
  # advantages per minibatch; ours bootstraps truncated episodes with V(final state) and
  # normalises advantages over the whole rollout.
run:
  seed: 0
  log_every: 8
  eval_every: 0
  eval_episodes: 32
  checkpoint_every: 1000
