"""The browser workbench (viser)."""
