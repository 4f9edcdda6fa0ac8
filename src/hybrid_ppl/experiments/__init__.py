"""The paper's experiments as code: :mod:`~hybrid_ppl.experiments.sysid` (the study) and
:mod:`~hybrid_ppl.experiments.figures` (its figures and tables). Run them from the command line
with ``hybrid-ppl sysid``."""
