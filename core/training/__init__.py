"""Training data and loops for the learned parts: ``python -m hifi3d.core.training.completion`` (KAPLAN
U-Net) and ``python -m hifi3d.core.training.texture`` (MVSR), plus the completion benchmark protocol.

Left out of the extension zip: the run-time pipelines never import this package (nor ``synth``).
"""
