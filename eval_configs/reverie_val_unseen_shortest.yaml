# tagavlm eval --config eval_configs/reverie_val_unseen_shortest.yaml --data-dir $DATA
# Oracle sanity check on REVERIE val_unseen (3,521 instructions): walks to the nearest viewpoint that
# sees the target and names the target (oracle_object): SR = OSR = SPL = RGS = RGSPL = 100.
# Without oracle_object it predicts no object (RGS 0).
dataset: reverie
agent: shortest
split: val_unseen
output: runs/reverie_shortest_val_unseen
batch_size: 8
max_decisions: 15  # DUET's REVERIE budget (run_reverie.sh: --max_action_len 15)
seed: 0
agent_options:
  oracle_object: true
