"""GeCO policy server: placeholder until the server issue lands (see DESIGN.md §5-§7)."""

__version__ = "0.1.0"
__all__ = ["__version__"]
