"""``cctnet eval``: the place-recognition protocol, one module per stage.

protocol.py (config, databases), ground_truth.py, scorers.py (CCTNet and the recogniser), baselines.py,
report.py (results, table, plots), runner.py (scorers built and run).
"""

from model.evaluation.baselines import BASELINES, check_baselines
from model.evaluation.ground_truth import ground_truth
from model.evaluation.protocol import EvalConfig, database_of, path_lengths
from model.evaluation.report import MethodResult, format_table, method_row
from model.evaluation.runner import build_scorers, evaluate_scorer, run_evaluation

__all__ = ["BASELINES", "EvalConfig", "MethodResult", "build_scorers", "check_baselines", "database_of",
           "evaluate_scorer", "format_table", "ground_truth", "method_row", "path_lengths", "run_evaluation"]
