"""Data collection: exploration episodes on many worlds into one dataset store (docs/design.md section 5)."""
