"""A study's analysis beyond the tests: its exclusion rules (``rules``), who was excluded
and why (``flow``) and the sample size it needs (``power``)."""
