# SPDX-License-Identifier: GPL-3.0-or-later
"""Comparison renders (``render_cmp.py``, a development tool: not in the extension zip, and nothing else in the
add-on imports it): one scene, each BTF representation, images, errors, timings, report.

Methods (modes): ``reference`` (for a synthetic source the closed-form ground truth, for a measured source
barycentric interpolation of the measured data), ``neural`` (exact key lights: the paper's decoder per modeled
light, OSL), ``closure`` (closure mode: the lobe decoder's OSL closures, lit by Cycles), ``closure_nodes`` (the
same closure material with Representation PCA and OSL off: its closure node group, SVM), ``pca`` (the raw-BTF
PCA: the PCA asset's emission node group), ``lambert`` (mean albedo, diffuse BSDF); one render per asset that
has the mode.

Without ``--asset`` (the bare command: the embedded synthetic fabric) the asset modes use small assets fitted on
first use with ``python -m trainer fit`` (a PCA asset and a neural asset with lobe decoder and closure tables;
the trainer's progress streams to stderr), cached in ``--cache`` (default ``render_cmp_cache/`` in the current
folder), keyed by the source's fingerprint and the fit arguments, so a changed source or budget refits;
``--no-fit`` skips those modes instead. Modes without an asset are listed in the report as skipped.

The reference is evaluated in numpy at each pixel's shading point, read from a Cycles render of the same scene
with AOV passes (UV, shading normal, tangent, view vector, position): the same geometry, camera and pixel centres
as every other render, but exact values rather than a second approximation of the BTF. The key light (sun,
point or spot) reaches it through the project's one light model, ``osl.lights``, as the shaders see it.

All renders use direct light only from the key light (no bounces), a tiny pixel filter (so each pixel samples
its centre, like the AOV pass) and no denoiser, so differences are the representations' own.

Modules: ``config`` (modes, defaults, the one error), ``cli`` (arguments, the run), ``validation`` (everything
checked before the first render), ``assets`` (first-use fits and their cache), ``scene`` (default scene, render
settings, AOV and Lambert materials, the key light's parameters), ``render`` (a render to EXR and back),
``reference`` (the ground-truth image), ``plan`` (which renders), ``report`` (tables, JSON, PNGs, plots).
Imported as ``<package>.blender_addon.comparison`` (``trainer.identity``), so its relative imports reach the
add-on, the trainer and the light model under one identity.
"""
