"""Physical terms, one module per effect, each a value (``sphjax.physics.terms``).

Every term is a frozen dataclass with one signature, ``term.pair(ctx, params) ->
Contribution`` (its per-row sums over a ``PairContext``), a stage, the rows it runs on,
and an optional per-particle post-step. ``terms.terms_for(spec)`` derives a scene's tuple;
``rates.make_rates`` folds over it; ``strategy`` lays the rows out (dense, sparse,
blocked, wall and outflow row groups). The per-pair kernels the terms call
(``pressure.acceleration``, ``les.velocity_gradient``, ...) stay plain functions."""
