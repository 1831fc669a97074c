"""Evaluation: ``metrics`` (MMA, areas, summaries), ``sweep`` (the resolution sweep),
``baselines`` (published cache-top curves)."""
