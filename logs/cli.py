"""The ``fbnav`` command line (placeholder; filled in by the foundation work)."""

def main() -> int:
    return 0
