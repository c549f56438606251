"""Monte-Carlo studies: the spec (``schema``, ``parse``, ``sampler``, ``spec``, ``default.toml``), the engine, the
chunk store, ``run_sweep``, results, summaries and statistics. Imports only ``jaxdelay.loop`` and below."""
