"""Everything that knows a harness: the built-in MatterSim-free R2R harness, DUET and MapGPT
drop-in agents, and the synthetic world. Depends on ``tagavlm_plugin``, never the reverse."""
