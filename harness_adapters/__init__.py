"""Everything that knows a harness: the built-in MatterSim-free R2R harness, DUET and MapGPT
drop-in agents, and the synthetic world. Depends on ``tagavlm_plugin``, never the reverse.

Importing the package registers the DUET-dict observation converter (``observations.from_duet``),
so the plugin's agents accept DUET-shaped dicts passed to them directly."""
from . import observations  # noqa: F401  (registers the converter)
