"""ftp1_jax: FTP-1, a foundation tactile policy, in JAX and Flax NNX."""

__version__ = "0.1.0"
