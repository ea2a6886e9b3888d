"""The maths: pure functions of arrays — linear algebra, the reward network and its
Bradley–Terry likelihood, scoring the pool (:mod:`.scoring`) and evaluation
(:mod:`.evaluation`). Nothing here knows a dataset format or a run config
(docs/architecture.md)."""
