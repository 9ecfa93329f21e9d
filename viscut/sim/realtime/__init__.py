"""``viscut cut``: the controller against wall-clock time, on a robot and a camera behind the
Protocols of :mod:`viscut.io.base`.

The controller's two paths run in two processes, each with its own copy of the controller
built from the scenario (Python threads share one interpreter lock, and a vision thread held
the control loop past its deadlines):

* the **control loop** (:mod:`~viscut.sim.realtime.runner`, this process, pinned to the first
  core) wakes at every robot period, commands, and adopts the frames' results;
* the **vision process** (:mod:`~viscut.sim.realtime.vision_process`) takes each frame (the
  newest, when frames queue up), runs the controller's frame path on its copy and sends back
  the state it left.

With ``--robot sim --camera sim`` the plant runs in a third process
(:mod:`~viscut.sim.realtime.plant_process`), stepping the physics against the wall clock;
joint readings and commands cross in shared memory (:mod:`~viscut.sim.realtime.shm`), frames
through a pipe. Which core and priority each process gets: :mod:`viscut.sim.sched`. The
command's front end: :mod:`~viscut.sim.realtime.command`.
"""

from viscut.sim.realtime.command import cut_to_folder, dry_run_report, parse_robot, robot_line
from viscut.sim.realtime.plant_process import PlantProcess, SimCamera, SimRobot
from viscut.sim.realtime.runner import MISS_STREAK, CutResult, run_cut, workspace_box

__all__ = [
    "PlantProcess",
    "SimRobot",
    "SimCamera",
    "CutResult",
    "run_cut",
    "workspace_box",
    "MISS_STREAK",
    "parse_robot",
    "dry_run_report",
    "robot_line",
    "cut_to_folder",
]
