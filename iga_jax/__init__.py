"""iga-jax core: configs, the IGANet decoder, loss, metrics and the feature-cache format.

Importing `iga_jax` itself stays light (no jax): `iga_jax.config`, `iga_jax.features` and
`iga_jax.metrics` need only numpy; `iga_jax.model` and `iga_jax.loss` need jax/flax.
"""

__version__ = "0.1.0"
