"""The runner's fault-injection hook the tests pass in (``RunContext.after_unit``)."""

import os
import signal
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class KillOnce:
    """SIGKILL the process running unit (stage, scene) the first time its outputs are written
    and its marker is not; the flag file it creates lets the retry go through."""

    stage: str
    scene_id: str
    flag: str

    def __call__(self, stage: str, scene_id: str, tmp_dir: Path) -> None:
        if (stage, scene_id) == (self.stage, self.scene_id) and not os.path.exists(self.flag):
            Path(self.flag).write_text("killed\n")
            os.kill(os.getpid(), signal.SIGKILL)
