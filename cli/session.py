"""Everything a command needs from the global options: config, store, runner."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from cli.verbosity import Verbosity
from pipeline.config import LoadedConfig, find_config, load_config
from pipeline.errors import ConfigError
from pipeline.registry import StageRegistry
from pipeline.runner import Runner, make_runner
from pipeline.storage import uri_scheme
from pipeline.store import ArtifactStore, open_store


@dataclass
class Session:
    config_path: Path | None = None
    artifacts: Path | str | None = None  # a directory, or a URI such as s3://bucket/prefix
    overrides: list[str] = field(default_factory=list)
    verbosity: Verbosity = Verbosity.NORMAL  # the global -q / -v
    _registry: StageRegistry | None = None

    @property
    def registry(self) -> StageRegistry:
        if self._registry is None:
            from pipeline.registry import load_registry
            from stages import default_registry

            self._registry = load_registry(default_registry(), self._plugins())
        return self._registry

    def plugin_sources(self) -> list[Path]:
        """The source files of the plugins' top-level packages: the code a record of an answer also depends on."""
        import importlib.util

        files: list[Path] = []
        for name in self._plugins():
            spec = importlib.util.find_spec(name.split(".")[0])
            if spec is None or spec.origin is None:
                continue
            roots = [Path(p) for p in spec.submodule_search_locations or []]
            files += sorted(f for r in roots for f in r.rglob("*.py")) if roots else [Path(spec.origin)]
        return files

    def _plugins(self) -> list[str]:
        from pipeline.config import plugin_names, read_toml

        path = self.config_path or find_config()
        return plugin_names(read_toml(path), path) if path and path.exists() else []

    def artifacts_root(self, loaded: LoadedConfig | None) -> Path | str | None:
        """--artifacts / HYPERDCM_ARTIFACTS (a Path, or the URI string of an object store), else None."""
        given = self.artifacts if self.artifacts is not None else os.environ.get("HYPERDCM_ARTIFACTS") or None
        # a relative directory is the working directory's, made absolute here so that every `store`,
        # `path` and `data` a command prints (JSON included) names the same folder from anywhere,
        # as the config's own [store] path (relative to the config file) always did
        if given is not None:
            if isinstance(given, str) and uri_scheme(given):
                return given
            from pipeline.home import expand_home

            return expand_home(given, "--artifacts (or HYPERDCM_ARTIFACTS)").absolute()  # HYPERDCM_ARTIFACTS='~/store': no shell expanded it
        return None if loaded is not None else Path("artifacts").absolute()

    def load(self, required: bool = True) -> LoadedConfig:
        path = self.config_path or find_config()
        if path is None and required:
            raise ConfigError(
                "no hyperdcm.toml found here or in a parent directory; run `hyperdcm-pipe init` "
                "(or `hyperdcm-pipe init --demo`), or pass --config PATH"
            )
        return load_config(path, self.overrides, self.registry.names)

    def _open_store(self, loaded: LoadedConfig) -> ArtifactStore:
        return open_store(loaded.config.store, loaded.base_dir, self.artifacts_root(loaded))

    def runner(self) -> Runner:
        loaded = self.load()
        runner = make_runner(loaded, self.registry, self._open_store(loaded))
        for name in loaded.overridden_stages:  # a --set for a stage this command does not plan is never ignored silently
            runner.stage_config(name)
        return runner

    def store(self) -> ArtifactStore:
        """The store, from the config when there is one (cache commands work without)."""
        path = self.config_path or find_config()
        if path is None:
            root = self.artifacts_root(None)
            assert root is not None
            from pipeline.config import StoreSettings

            return open_store(StoreSettings(), Path.cwd(), root)
        return self._open_store(self.load())
