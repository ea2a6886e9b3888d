"""Trajectory data and what is built from it: datasets (:mod:`.datasets`), segment pairs,
pools and the test split (:mod:`.pairs`), the synthetic annotators (:mod:`.oracles`), and
M models scored on many pairs (:mod:`.pair_scoring`). See docs/architecture.md."""
