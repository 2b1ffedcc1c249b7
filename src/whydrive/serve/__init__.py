"""The passenger dashboard and the tamper-evident forensic log (PAPER.md s.5)."""
