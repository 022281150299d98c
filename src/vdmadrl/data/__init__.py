"""From VitalDB (the open dataset, a local copy, or the synthetic cohort) to the dataset.

Modules (import them directly; nothing is imported here):

* :mod:`~vdmadrl.data.vitaldb`: the only module that talks to VitalDB (the API, or a folder);
* :mod:`~vdmadrl.data.vitalfile`: the ``.vital`` file format (a fast writer, the readers);
* :mod:`~vdmadrl.data.cohort`: case selection from the clinical table, with the funnel;
* :mod:`~vdmadrl.data.preprocess`: one case's raw records to a 30-s trajectory, or why not;
* :mod:`~vdmadrl.data.prepare`: `data prepare`: source -> cohort -> cases -> dataset + report;
* :mod:`~vdmadrl.data.dataset`: the Parquet schema, loading, the case-level train/test split;
* :mod:`~vdmadrl.data.fixtures`: small VitalDB-like cases for tests and benchmarks.
"""
