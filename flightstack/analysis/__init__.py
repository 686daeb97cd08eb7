"""Analysis of runs: load MCAP logs into numpy, judge the throw, plot, report.

For scripts and notebooks::

    from flightstack.analysis import load_run
    run = load_run("runs/demo/run.mcap")          # also unfinished files
    sp = run.topics["/setpoint"]
    sp.t, sp["a_q"], sp["omega"]                   # seconds, (N,), (N, 3)

    from flightstack.analysis import analyze_run
    summary = analyze_run("runs/demo")            # writes runs/demo/report/
"""

from flightstack.analysis.load import RunData, TopicData, load_run
from flightstack.analysis.report import analyze_directory, analyze_run, find_runs
from flightstack.analysis.summary import Analysis, build_analysis, build_summary
from flightstack.analysis.throw import ThrowCriteria, ThrowResult, evaluate_throw

__all__ = [
    "Analysis",
    "RunData",
    "ThrowCriteria",
    "ThrowResult",
    "TopicData",
    "analyze_directory",
    "analyze_run",
    "build_analysis",
    "build_summary",
    "evaluate_throw",
    "find_runs",
    "load_run",
]
