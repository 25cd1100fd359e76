"""Raters you can trust: class anchors, attention checks, re-shown clips (repeats) and the
test-retest agreement they are measured by (agreement); docs/crowd-studies.md."""
