"""Layer 4: studies, one ``run(config) -> results`` per thesis table / figure."""
