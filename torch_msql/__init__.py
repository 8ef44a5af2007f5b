"""torch_msql: model-free optimal output-feedback tracking by multistep Q-learning, in PyTorch.

A small public API over the modules underneath:

    >>> import torch_msql as tm
    >>> plant = tm.LinearPlant.ups_inverter(Ro=[40.0, 50.0, 60.0])      # 3 episodes
    >>> ref = tm.Exosystem.sinusoid(freq_hz=50.0, amplitude=1.0, phase=0.0, T=1e-4)
    >>> problem = tm.TrackingProblem(plant, ref, Q=0.1, R=1e-3, gamma=0.009, window=2)
    >>> truth = problem.ground_truth()                                   # H*, K* (model-based)
    >>> learner = tm.MultistepQLearner(problem, tm.LearnerSettings(), tm.Probing("gaussian", 0.05,
    ...                                problem.batch, 1, seed=0))
    >>> while not learner.done:
    ...     info = learner.step()

A plant of your own behind the batched ``reset() -> y`` / ``step(u) -> y`` protocol (:class:`Plant`)
enters as ``TrackingProblem(BlackBoxPlant(my_plant), ...)``; ``controller_from_result(run_dir)``
gives a finished run's learned controller as a python-control ``StateSpace``.
"""

from . import _startup  # noqa: F401  (first: Ctrl-C while torch loads, under a command line)
from .baselines.bptt import BPTTLearner, BPTTSettings
from .errors import ConfigError, MsqlInputError, NumericalError, PlantError, RiccatiError
from .system.evaluation import discounted_cost, rollout, tracking_rms
from .system.exosystem import Exosystem
from .baselines.identify import IdentifyLearner
from .learning.base import step_size
from .learning.value_iteration import IterationInfo, LearnerSettings, MultistepQLearner
from .system.plant import LinearPlant, zero_order_hold
from .learning.hybrid import HybridLearner
from .learning.policy_iteration import PolicyIterationLearner
from .learning.probing import Probing
from .learning.rules import UpdateRule
from .system.problem import LoopState, TrackingProblem
from .system.protocol import BlackBoxPlant, LinearSimulator, Plant
from .system.reconstruction import Window, WindowedReconstruction, observability_index, reconstruction_matrices
from .learning.status import Status
from .system.riccati import GroundTruth, ground_truth
from .run.export import controller_from_result
from .run.configured import problem_from_config, run_config
from .run.learn import learn
from .run.result import Result

__all__ = [
    "learn", "Result", "run_config", "problem_from_config",
    "ConfigError", "MsqlInputError", "NumericalError", "PlantError", "RiccatiError",
    "Exosystem", "LinearPlant", "zero_order_hold", "TrackingProblem", "LoopState",
    "Plant", "BlackBoxPlant", "LinearSimulator", "controller_from_result",
    "Window", "WindowedReconstruction", "observability_index", "reconstruction_matrices",
    "GroundTruth", "ground_truth", "Probing",
    "LearnerSettings", "IterationInfo", "MultistepQLearner", "UpdateRule", "step_size",
    "PolicyIterationLearner", "HybridLearner", "Status", "IdentifyLearner", "BPTTLearner", "BPTTSettings",
    "CriticLearner",
    "rollout", "tracking_rms", "discounted_cost",
]
__version__ = "0.1.0"


def __getattr__(name):
    # The critic needs Lightning, whose import takes seconds: load it only when asked for.
    if name == "CriticLearner":
        from .baselines.critic import CriticLearner
        return CriticLearner
    raise AttributeError(f"module 'torch_msql' has no attribute {name!r}")
