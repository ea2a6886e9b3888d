"""What every layer uses: validated settings (:mod:`.fields`) and optional dependencies
(:mod:`.extras`). See docs/architecture.md."""
