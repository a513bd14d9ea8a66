"""The experiments (paper Section V and beyond): what is trained, under which budget, and
what is written about it.

`presets` (the budgets, plain data for the command line's help), `probe` (what a step
costs), `compare` (one problem, every architecture, one budget), `equal_time` (the
efficient network against Table I's at equal CPU time), `reproduce` (Table II over the
problems), `recipes` (training recipes under one time budget), `tune` and `tune_report`
(the Optuna study), `report` and `plots` (the Markdown, tables and figures of a folder).

May import the core (config, train, runs, data, models, problems) and each other, in that
order: presets and probe first, reports below the commands that write them. Nothing below
imports from here."""
