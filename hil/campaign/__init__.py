"""HIL campaigns: parameter sweeps and Monte-Carlo studies of the co-simulated experiments on Dask.

``beamctl campaign SPEC.toml`` (:mod:`hil.campaign.command`): the spec (:mod:`~hil.campaign.spec`)
expands into cases; each case (:mod:`~hil.campaign.case`) is an in-process co-simulation
(:mod:`hil.cosim`) run on a Dask worker (:mod:`~hil.campaign.runner`); the rows land in a results
folder (:mod:`~hil.campaign.store`); the summary and figures come from the table
(:mod:`~hil.campaign.report`). Documented in docs/campaigns.md.
"""
