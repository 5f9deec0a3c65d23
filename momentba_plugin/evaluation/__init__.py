"""Evaluation above the VO: experiments over sequences x methods x repeats, and what they produce.

Modules: experiment (experiment files, presets' roots, the job matrix), jobs (one run, reused when
finished, scored by `vo.evaluation.evaluate_run`), reference (the OpenCV two-view reference),
backends (sequential, process pool, Ray), pipeline (plan -> rows, the dry-run matrix), statistics
(lost-run policy, mean ± std over repeats, averages, paired bootstrap), tables (Markdown, LaTeX,
CSV in the paper's layouts), results (the files in OUT). Imported only when used.
"""
