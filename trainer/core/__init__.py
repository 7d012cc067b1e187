"""The trainer's numpy core: what Blender imports (it ships numpy, not torch or scipy).

Errors, angular samplings, the dataset model, preprocessing (whitening, log), the numpy decoder, EXR, atomic
writes, the architecture presets, progress lines, the asset format (``asset`` and its parts), the closures and
their tables, the lobe decoder, the focus requirements, reconstruction and the directional albedo. It imports
nothing from the other subpackages; scipy only lazily, when a PCA asset is interpolated (``interpolate``).
tests/unit/test_trainer_core.py imports every module here with torch and scipy blocked.
"""
