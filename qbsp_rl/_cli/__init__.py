"""Sub-commands of the ``qbsp-rl`` command (one module each, see :mod:`qbsp_rl.cli`)."""
