"""XLA_FLAGS presets for the GPU benchmarks (imports no JAX: set the flags before the backend starts).

``--command-buffer`` presets (XLA's ``--xla_gpu_enable_command_buffer``, which lists the command types XLA records
into CUDA graphs):

- ``default``: the flag is not set (the installed XLA's default list);
- ``off``: an empty list, every kernel is launched one by one;
- ``while``: the usual types plus ``WHILE`` and ``CONDITIONAL``, so a whole ``lax.while_loop`` / ``fori_loop``
  (the sampler's step loop, the scanned layers) can become one graph.
"""

from __future__ import annotations

import os

COMMAND_BUFFER_TYPES = {
    "off": "",
    "while": "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL",
}
COMMAND_BUFFER_PRESETS = ("default", *COMMAND_BUFFER_TYPES)


def command_buffer_flag(preset: str) -> str:
    """The XLA flag of a ``--command-buffer`` preset ('' for ``default``)."""
    if preset not in COMMAND_BUFFER_PRESETS:
        raise ValueError(
            f"unknown command-buffer preset {preset!r}; expected one of {COMMAND_BUFFER_PRESETS}"
        )
    if preset == "default":
        return ""
    return f"--xla_gpu_enable_command_buffer={COMMAND_BUFFER_TYPES[preset]}"


def set_xla_flags(command_buffer: str = "default", extra: str = "") -> str:
    """Append the preset's flag and ``extra`` (raw XLA flags) to ``$XLA_FLAGS`` and return the new value.

    Call before JAX starts its backend (before the first ``jax.devices()`` or computation): XLA reads the variable
    once per process.
    """
    parts = [os.environ.get("XLA_FLAGS", ""), command_buffer_flag(command_buffer), extra]
    value = " ".join(p for p in (x.strip() for x in parts) if p)
    if value:
        os.environ["XLA_FLAGS"] = value
    return value
