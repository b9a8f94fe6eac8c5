"""Physical terms, one module per effect. Each pair term has the signature
``term(ctx: PairContext, params) -> per-pair array`` and is summed in one neighbour pass
by ``sphjax.physics.rates``."""
