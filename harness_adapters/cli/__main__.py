"""``python -m harness_adapters.cli ...`` (what ``torchrun`` / ``accelerate launch -m`` run): the ``tagavlm``
console script."""
import sys

from harness_adapters.cli import main

sys.exit(main())
