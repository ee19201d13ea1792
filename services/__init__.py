"""The MEgoVista service (DESIGN 7): REST uploads, PostgreSQL state, S3 storage, QC-gated publishing.

The service wraps :mod:`megovista_core` and never changes what a stage computes: a stage still
runs on local files through :func:`megovista_core.stage.run_stage`; the service moves files
between the object store and a scratch folder, records state in the database and decides when
labels are published. Settings are built once per process (:class:`~services.settings.ServiceSettings`)
and passed down explicitly.
"""
