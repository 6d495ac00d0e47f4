"""Experiments: many runs and what they show.

reproduce   the paper's experiment: tables, comparisons, figures
suites      several algorithms on several envs at equal env steps (`reproduce --suite`)
verdict     the paper's claims judged from censored data
sweep       grids, random points and TPE tuning, on this machine or on Ray
"""
