"""The model-based loop (``lagnet mbrl``): act in the real env, fit the world model to everything
seen, train the agent in the dream (or plan with the model), repeated; resumable exactly.

One module per concept:

- :mod:`~world_model.mbrl.config`: the options (:class:`MBRLConfig`) and the seeds of the stages;
- :mod:`~world_model.mbrl.loop`: the loop itself (:func:`run`, :func:`load_run`);
- :mod:`~world_model.mbrl.collection`: real episodes, recorded whole and cut into sequences;
- :mod:`~world_model.mbrl.fit`: the model stage;
- :mod:`~world_model.mbrl.agents` and :mod:`~world_model.mbrl.agent_checkpoint`: the SB3 agent,
  its training in the dream and its files (tensors and JSON, never a pickle);
- :mod:`~world_model.mbrl.rundir`, :mod:`~world_model.mbrl.state` and :mod:`~world_model.mbrl.outputs`:
  the run directory (its names, lock and the rules that keep every write inside it), its committed
  ``state.json``, and what is derived from a committed iteration.
"""

from world_model.mbrl.agent_checkpoint import ALGOS, load_agent
from world_model.mbrl.collection import EpisodeRecorder, check_planner, collect, evaluate_agent, to_sequences
from world_model.mbrl.config import (
    OPTION_HELP,
    SIZES,
    STAGES,
    MBRLConfig,
    MBRLConfigError,
    default_config,
    stage_seed,
)
from world_model.mbrl.loop import MBRLResult, check_start, load_run, run
from world_model.mbrl.outputs import sync_outputs
from world_model.mbrl.rundir import RunDirectoryError, RunInUseError, check_not_in_use
from world_model.mbrl.state import check_resumable, read_state

__all__ = [
    "MBRLConfig", "MBRLConfigError", "MBRLResult", "run", "default_config", "read_state", "load_run", "evaluate_agent",
    "EpisodeRecorder", "to_sequences", "ALGOS", "RunDirectoryError", "RunInUseError", "sync_outputs", "load_agent",
    "check_not_in_use", "check_resumable", "check_planner", "check_start", "collect",
    "stage_seed", "OPTION_HELP", "SIZES", "STAGES",
]
