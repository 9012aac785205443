"""The ingest presets (``default.toml``, ``reference.toml``), installed as ``bptdata.pipelines``."""
