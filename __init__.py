# SPDX-License-Identifier: GPL-3.0-or-later
"""Neural BTF extension entry point: register/unregister only."""


def register():
    pass


def unregister():
    pass
