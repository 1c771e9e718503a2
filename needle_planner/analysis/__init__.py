"""Experiment harnesses above the core: they measure the core, the core never imports them.

:mod:`.tradeoff` measures the speed/accuracy trade-off of the fidelity levels and of the
model-reduction rules.
"""
