"""Judging policies: rollouts on patients, metrics, off-policy estimates, tables, the report.

Modules (import them directly; nothing is imported here):

* :mod:`~vdmadrl.eval.policies`: the policy protocol, trained agents, the PID, the clinician;
* :mod:`~vdmadrl.eval.rollout`: policies run on patients into one tidy frame;
* :mod:`~vdmadrl.eval.metrics`: per-case metrics as pure functions (``METRICS``), summaries;
* :mod:`~vdmadrl.eval.phases`: induction, maintenance and emergence metrics, the worst cases;
* :mod:`~vdmadrl.eval.stats`: paired bootstrap intervals and rank agreement;
* :mod:`~vdmadrl.eval.paired`: every policy against the clinician and the PID, case by case;
* :mod:`~vdmadrl.eval.ope`: off-policy evaluation from the logged cases (FQE, WIS);
* :mod:`~vdmadrl.eval.tables`: the report's tables (DataFrames in, ``Table`` out);
* :mod:`~vdmadrl.eval.figures`: the evaluation's figures (draw only);
* :mod:`~vdmadrl.eval.evaluation`: the evaluation report: figures, reading, one builder;
* :mod:`~vdmadrl.eval.ablation`: the ablation report of the robust-agent variants;
* :mod:`~vdmadrl.eval.model_tables`: the tables of the stages before (models, funnel);
* :mod:`~vdmadrl.eval.model_report`: `sim compare`'s files (CSVs, ``tables.md``, Figs. 5-7);
* :mod:`~vdmadrl.eval.model_figures`: the figures of the data and the patient models;
* :mod:`~vdmadrl.eval.report`: ``Report`` -> ``report.md`` and a self-contained ``report.html``.
"""
