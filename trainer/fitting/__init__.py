"""Fitting, above the core (imports ``trainer.core`` only, no torch): the PCA fit, the training arrays of a
dataset (``prepare``), the focus plan of ``fit --focus`` (``focus_fit``) and the evaluation of an asset against
a dataset (``evaluate``). A PCA asset's evaluation needs scipy (the core's ``interpolate``)."""
