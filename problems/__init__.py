"""The domains: environments (gymnasium API), behaviour policies, data collection.

- ``linear``: the double integrator under goal-conditioned LQR (the paper's appendix).
- ``reacher``, ``supply_chain``, ``vehicle_routing``: the paper's other domains.
- ``paper``: the paper's published tables, to print beside ours.
"""
