"""The package version, in one place: ``pyproject.toml`` reads it from here (setuptools'
dynamic ``version = {attr = "lmdp._version.__version__"}``), ``lmdp.__version__``,
``lmdp --version`` and the ``lmdp_version`` of saved files import it."""

__version__ = "0.2.0"
