"""Data collection: exploration episodes on many worlds into one dataset store (DESIGN.md section 5)."""
