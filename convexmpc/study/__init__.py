"""The quadruple-tank study: plant and controller registries, the comparison, fault scenarios, reports, the CLI."""
