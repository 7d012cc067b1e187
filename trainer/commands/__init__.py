"""The command line, ``python -m trainer`` (``cli.main``): the argparse and subcommand bodies (``cli``,
``cli_commands``), the fit (``cli_fit``), ``demo`` and ``compare``. The only subpackage that may import all
the others."""
