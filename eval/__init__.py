"""The Track Alpha evaluation harness: 100 seeds in one vmapped call, KPIs, grade, plots, video."""
