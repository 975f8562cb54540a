"""Studies: experiment files run as sweeps, their results, metrics and statistics, the pre-registered
analysis, reports, figures and the robustness curve.
"""
