import jax

# float64 is needed by the gradient and brute-force checks; arrays are still created with
# the dtype each test asks for (sphjax casts explicitly), so float32 paths stay float32.
jax.config.update("jax_enable_x64", True)
