# tagavlm eval --config eval_configs/baseline_random_val_unseen.yaml --data-dir $DATA
# Seeded random walk over the candidates, 5 moves then stop (comparable with the R2R paper's
# random baseline). Expected on val_unseen: SR about 13 (R2R paper: about 16).
agent: random
split: val_unseen
output: runs/baseline_random_val_unseen
batch_size: 8
max_decisions: 15
seed: 0
agent_options:
  max_moves: 5
