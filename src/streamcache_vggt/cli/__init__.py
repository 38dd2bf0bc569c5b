"""Command-line interface (`streamcache-vggt`); not part of the Hub code."""
