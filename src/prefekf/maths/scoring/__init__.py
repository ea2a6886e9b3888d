"""Scoring the pool, the maths: acquisition scores and selection rules
(:mod:`.acquisition`), reusing posterior draws by importance weights (:mod:`.amortised`),
and M reward networks on many states (:mod:`.state_rewards`). The pairs come in through
:mod:`prefekf.data.pair_scoring`, the passes through :mod:`prefekf.learning.passes`."""
