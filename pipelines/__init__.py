"""The ingest presets (``default.toml``, ``strict.toml``, ``reference.toml``), installed as
``bptdata.pipelines``."""
