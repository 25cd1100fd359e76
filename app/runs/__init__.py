"""Run control: researchers pause, resume and stop trainer runs; which runs workers may claim."""
