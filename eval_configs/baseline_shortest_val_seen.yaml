# tagavlm eval --config eval_configs/baseline_shortest_val_seen.yaml --data-dir $DATA
# Oracle sanity check on val_seen (1,021 episodes). Expected: SR = OSR = SPL = 100, NE = 0.
agent: shortest
split: val_seen
output: runs/baseline_shortest_val_seen
batch_size: 8
max_decisions: 15
seed: 0
