# rl-zoo3 hyperparameters for assemblerl's environments (PPO, the paper's algorithm).
#   python -m rl_zoo3.train --algo ppo --env assemblerl/ProcTable-v0 \
#       --gym-packages assemblerl -conf <this file>
# rl-zoo3 evaluates policy_kwargs as Python: the import gives the paper's GCN + 2x256 MLP.
assemblerl/ProcTable-v0:
  n_timesteps: 4000
  policy: "MultiInputPolicy"
  n_steps: 128
  batch_size: 64
  n_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  env_kwargs:
    encoder: "pointnet2"
  policy_kwargs: "__import__('assemblerl.policy', fromlist=['policy_kwargs']).policy_kwargs()"
assemblerl/Lack-v0:
  n_timesteps: 4000
  policy: "MultiInputPolicy"
  n_steps: 128
  batch_size: 64
  n_epochs: 10
  learning_rate: 3.0e-4
  ent_coef: 0.01
  policy_kwargs: "__import__('assemblerl.policy', fromlist=['policy_kwargs']).policy_kwargs()"
