"""Everything a command needs from the global options: config, store, runner."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import LoadedConfig, find_config, load_config
from pipeline.errors import ConfigError
from pipeline.registry import StageRegistry
from pipeline.runner import Runner, make_runner
from pipeline.store import ArtifactStore


@dataclass
class Session:
    config_path: Path | None = None
    artifacts: Path | None = None
    overrides: list[str] = field(default_factory=list)
    _registry: StageRegistry | None = None

    @property
    def registry(self) -> StageRegistry:
        if self._registry is None:
            from pipeline.config import read_toml
            from pipeline.registry import load_registry
            from stages import default_registry

            path = self.config_path or find_config()
            plugins = read_toml(path).get("project", {}).get("plugins", []) if path and path.exists() else []
            self._registry = load_registry(default_registry(), plugins)
        return self._registry

    def artifacts_root(self, loaded: LoadedConfig | None) -> Path | None:
        if self.artifacts is not None:
            return self.artifacts
        env = os.environ.get("HYPERDCM_ARTIFACTS")
        if env:
            return Path(env)
        return None if loaded is not None else Path("artifacts")

    def load(self, required: bool = True) -> LoadedConfig:
        path = self.config_path or find_config()
        if path is None and required:
            raise ConfigError(
                "no hyperdcm.toml found here or in a parent directory; run `hyperdcm-pipe init` "
                "(or `hyperdcm-pipe init --demo`), or pass --config PATH"
            )
        return load_config(path, self.overrides, self.registry.names)

    def runner(self) -> Runner:
        loaded = self.load()
        return make_runner(loaded, self.registry, self.artifacts_root(loaded))

    def store(self) -> ArtifactStore:
        """The store, from the config when there is one (cache commands work without)."""
        path = self.config_path or find_config()
        if path is None:
            root = self.artifacts_root(None)
            assert root is not None
            return ArtifactStore(root)
        return self.runner().store
