"""Test defaults as in diffrax: float64 and strict dtype promotion.

float32 behaviour is tested explicitly (tests that build float32 Params)."""
import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
