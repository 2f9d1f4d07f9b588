"""Analysis of finished runs: maps and plots, report tables, decision probes, closed-loop outcomes."""
