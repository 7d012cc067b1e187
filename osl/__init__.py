# SPDX-License-Identifier: GPL-3.0-or-later
"""OSL shader generation (pure Python, no bpy): ``osl.generator.generate_osl``."""
