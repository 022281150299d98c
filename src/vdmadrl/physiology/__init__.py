"""The physiology engine: true patients, TCI pumps, the synthetic clinician, closed loops.

Modules (import them directly; nothing is imported here, so importing one stays cheap):

* :mod:`~vdmadrl.physiology.covariates`: covariates and the body-size scalars (LBM, FFM);
* :mod:`~vdmadrl.physiology.pk`: batched 3-compartment PK with an effect site, exact steps;
* :mod:`~vdmadrl.physiology.pd`: BIS surfaces, Su 2023 hemodynamics, stimulation, BT, RR, noise;
* :mod:`~vdmadrl.physiology.patient`: cohorts of true patients (covariates, variability);
* :mod:`~vdmadrl.physiology.tci`: Orchestra-like effect-site TCI pumps;
* :mod:`~vdmadrl.physiology.clinician`: the synthetic anesthesiologist (a policy);
* :mod:`~vdmadrl.physiology.timeline`: case timelines (anaesthesia, surgery, recording);
* :mod:`~vdmadrl.physiology.scenario`: what happens whatever the drugs (stimuli, ventilator);
* :mod:`~vdmadrl.physiology.simulate`: the 1-s closed loop (``simulate_cases``), the 30-s
  true-patient stepper for evaluation (``TruePatientSim``), the calibration statistics;
* :mod:`~vdmadrl.physiology.synth`: the synthetic VitalDB on disk: writes and checks it;
* :mod:`~vdmadrl.physiology.batches`: its seed plan and simulation batches;
* :mod:`~vdmadrl.physiology.devices`: what its monitors and pumps record, the ``.vital`` files;
* :mod:`~vdmadrl.physiology.clinical_table`: its ``cases.csv`` in VitalDB's 74 columns;
* :mod:`~vdmadrl.physiology.calibration`: its statistics against VitalDB's.
"""
