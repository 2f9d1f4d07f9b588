# tagavlm eval --config eval_configs/r4r_val_unseen_shortest.yaml --data-dir $DATA
# Oracle sanity check on R4R (make the split first: tagavlm make-r4r --data-dir $DATA --split val_unseen
# --output $DATA/r4r/R4R_val_unseen.json). Walks the shortest path from the start to the goal, so
# SR = SPL = 100 but nDTW = 100 only where the R4R reference is itself a shortest path (315 of 5,026
# paths); measured over the 45,234 instructions: see docs/BENCHMARKS.md.
dataset: r4r
agent: shortest
split: val_unseen
output: runs/r4r_shortest_val_unseen
batch_size: 8
max_decisions: 15  # DUET's run_r4r.sh budget (--max_action_len 15): a global action may cross several hops
seed: 0
