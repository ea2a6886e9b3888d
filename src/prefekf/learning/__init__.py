"""One run of active preference learning: the config (:mod:`.config`), the task
(:mod:`.task`), the scoring passes (:mod:`.passes`) and their schedule
(:mod:`.schedule`), the step functions and the host loop (:mod:`.loop`). See
docs/architecture.md."""
