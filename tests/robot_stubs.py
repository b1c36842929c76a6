"""Stand-ins for the robot runtime's links, shared by the runtime and robot-world tests."""

from __future__ import annotations

from typing import Any


class SerialStub:
    """A SerialLink stand-in without a gripper command: hands out frames, records wheels."""

    def __init__(self, frames: list[list[dict[str, Any]]]) -> None:
        self.frames = frames
        self.commands: list[tuple[float, float]] = []

    def poll(self) -> list[dict[str, Any]]:
        return self.frames.pop(0) if self.frames else []

    def send_command(self, left: float, right: float) -> bool:
        self.commands.append((left, right))
        return True
