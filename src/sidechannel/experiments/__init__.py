"""The experiments (paper Section V and beyond): what is trained, under which budget, and
what is written about it.

`presets` (the budgets, plain data for the command line's help), `probe` (what a step
costs), `launch` (the option checks, executors and progress board the commands share),
`compare` (one problem, every architecture, one budget), `equal_time` (the efficient
network against Table I's at equal CPU time), `reproduce` (Table II over the problems),
`recipes` (training recipes under one time budget), `tune`, `tune_space` and
`tune_report` (the Optuna study, its search space, its report), `report` and `plots` (the
Markdown, tables and figures of a folder).

May import the core (config, train, runs, data, models, problems) and each other, in that
order: presets, probe and launch first, reports below the commands that write them.
Nothing below imports from here."""
