"""The estimators: lifting and constraint sets, the paper's SDRs, the joint CWLS, candidate search,
observability, the Laplace check and the ``solve_window`` pipeline.
"""
