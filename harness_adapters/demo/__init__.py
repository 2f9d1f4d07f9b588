"""``tagavlm demo``: the synthetic world end to end (:mod:`harness_adapters.demo.pipeline`)."""
