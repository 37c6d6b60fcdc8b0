"""Repeatable measurements of the project, run from the checkout as modules
(``python -m benchmarks.NAME --help``); ``benchmarks/studies/`` holds the one-off studies, each with
its own README. Nothing in the installed packages imports this folder."""
