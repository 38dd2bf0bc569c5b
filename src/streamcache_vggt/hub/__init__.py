"""Tools around the hub core that are not hub code themselves (``trust_remote_code`` never ships them).

The package's top level is the hub core: exactly the modules `export.hub_code_files` copies next to an exported
model (the configuration, the model, the image processor, the pipeline and everything they import). This
sub-package holds what works *on* that code from outside: checkpoint resolution (`checkpoints`), conversion of
official VGGT / StreamVGGT checkpoints (`conversion`), loading any model spec (`loading`), the Hub export
(`export`), the post-import registration hooks (`import_hooks`) and the memory policies a tool offers by name
(`policy_choices`: the registered compressors and the upstream presets). `tests/test_layering.py` checks the split.
"""
