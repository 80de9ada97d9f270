"""`gassidy bench` and `gassidy sweep`: many `gassidy run`s, one table.

Modules, one job each:

- ``runs.py`` — one `gassidy run` as a subprocess (:class:`RunSpec` -> :class:`RunResult`)
  and the engines that run many of them (local thread pool, Ray tasks);
- ``suites.py`` — which sequences a suite holds, the --quick / full settings, and which
  real sequences are present under the data root;
- ``reference.py`` — the paper's published numbers (Tables I-III);
- ``machine.py`` — the machine, torch, the renderer backend and the git commit a report
  was made with;
- ``truth.py`` — a finished run's ground truth (trajectory, moving ids per frame);
- ``plots.py`` — trajectory top views and per-object decision timelines (PNG);
- ``report.py`` — report.json / report.md of a bench;
- ``results_page.py`` — the bench's section of the results page (docs/results.md),
  one section per suite, replaced by that suite's next run;
- ``grid.py`` — sweep grids (``--grid key=v1,v2``) and sweep.json / sweep.md.
"""
