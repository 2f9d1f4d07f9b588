# tagavlm eval --config eval_configs/baseline_shortest_val_unseen.yaml --data-dir $DATA
# Oracle sanity check of the built-in harness: walks the shortest path to the ground-truth goal
# (privileged). Expected: SR = OSR = SPL = 100, NE = 0, TL = 9.48 (mean start-goal geodesic).
agent: shortest
split: val_unseen
output: runs/baseline_shortest_val_unseen
batch_size: 8
max_decisions: 15
seed: 0
