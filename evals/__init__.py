"""htsched evaluation suite: does a schedule from the service help a learner on drifting tasks?

Run from the repository root: ``python -m evals.run [--quick] [--only ring,cliff,planning,deep]``.
See ``evals/README.md``.
"""
