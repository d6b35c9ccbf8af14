"""Which agent module trains which algorithm: member class, budget field, environment field.

The sweep service knows the agents only through this table and the module contract
(`Settings`, `Member`, `train_population`), imported lazily so that the results database works
without loading torch-heavy code until a sweep really trains. The settings classes (and the readout
they train with) live in a torch-free module (snnsweep.agents.settings), so spec validation never loads torch.
"""
from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from snnsweep.agents.settings import SETTINGS_BY_ALGORITHM, readout_of
from snnsweep.errors import UserError


@dataclass(frozen=True)
class Algorithm:
    name: str
    module: str
    member_class: str
    budget_field: str  # the settings field that holds a member's training budget
    budget_unit: str
    env_field: str  # the settings field naming the environment
    # whether ANN and spiking members train in one population (TD3: every member's critics are ANNs of
    # one shape, most of a step, and the population's actor holds both kinds); else one per network
    mixes_networks: bool = False
    # train_population takes snapshot_path= and continues a killed population from its last snapshot
    resumable: bool = False

    def load(self) -> ModuleType:
        try:
            return importlib.import_module(self.module)
        except ModuleNotFoundError as exc:
            if exc.name == self.module:
                raise UserError(f"algorithm {self.name!r} is not available: {self.module} is not installed") from exc
            raise

    def settings_type(self) -> type:
        return SETTINGS_BY_ALGORITHM[self.name]  # torch-free, for spec validation

    @property
    def readout(self) -> str:  # how the spiking network's output is read (snnsweep.snn.READOUTS)
        return readout_of(self.name)

    def settings_fields(self) -> dict[str, dataclasses.Field]:
        return {f.name: f for f in dataclasses.fields(self.settings_type())}

    def default_settings(self) -> Any:
        return self.settings_type()()

    def make_settings(self, values: dict[str, Any]) -> Any:
        fields = self.settings_fields()
        # TOML has arrays, the settings dataclasses tuples (hidden layer widths)
        fixed = {k: tuple(v) if isinstance(v, list) and isinstance(fields[k].default, tuple) else v for k, v in values.items()}
        return self.settings_type()(**fixed)

    def make_member(self, **kwargs: Any) -> Any:
        return getattr(self.load(), self.member_class)(**kwargs)


ALGORITHMS = {
    "dqn": Algorithm("dqn", "snnsweep.agents.dqn", "DQNMember", "episodes", "episodes", "env_id"),
    "td3": Algorithm("td3", "snnsweep.agents.td3", "TD3Member", "steps", "steps", "env", mixes_networks=True,
                     resumable=True),
}


def get_algorithm(name: str) -> Algorithm:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise UserError(f"unknown algorithm {name!r}; expected one of {', '.join(ALGORITHMS)}") from None
