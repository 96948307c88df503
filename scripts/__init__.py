"""Command-line scripts of crowd-cvar (train, evaluate, benchmark, render)."""
