"""Paths under a profile's ``<root>`` folder (see DESIGN.md section 3, "Store")."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Layout:
    """Where everything a profile writes lives.

    ``<root>/results/``                 hive-partitioned Parquet dataset (one file per job)
    ``<root>/artifacts/<stage>/<key>/`` checkpoints and datasets of one job
    ``<root>/mlflow.db``                embedded MLflow tracking database (sqlite)
    ``<root>/mlartifacts/``             MLflow artifact root
    ``<root>/report/``                  tables, figures, report.md / report.html
    ``<root>/ledger/``                  JSON records of running and failed jobs

    Properties only compute paths; :meth:`artifacts_dir` and :meth:`ensure` create folders.
    """

    root: Path
    tracking_uri_override: str | None = None

    def __post_init__(self) -> None:
        # Absolute, so that a sqlite URI and file URIs stay valid whatever the worker's cwd.
        object.__setattr__(self, "root", Path(self.root).expanduser().resolve())

    @property
    def results_dir(self) -> Path:
        """Root of the Parquet result dataset."""
        return self.root / "results"

    def result_path(self, study: str, stage: str, key: str) -> Path:
        """The committed result file of one job."""
        return self.results_dir / f"study={study}" / f"stage={stage}" / f"{key}.parquet"

    def artifacts_dir(self, stage: str, key: str, create: bool = True) -> Path:
        """``<root>/artifacts/<stage>/<key>/``, created on demand."""
        path = self.root / "artifacts" / stage / key
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path

    @property
    def mlflow_db(self) -> Path:
        """The sqlite file behind the default tracking URI."""
        return self.root / "mlflow.db"

    @property
    def mlflow_uri(self) -> str:
        """Tracking URI: an explicit override (e.g. a server) or ``sqlite:///<abs root>/mlflow.db``."""
        if self.tracking_uri_override:
            return self.tracking_uri_override
        return f"sqlite:///{self.mlflow_db}"

    @property
    def mlartifacts(self) -> Path:
        """MLflow artifact root folder."""
        return self.root / "mlartifacts"

    @property
    def mlartifacts_uri(self) -> str:
        """MLflow artifact root as a file URI."""
        return self.mlartifacts.as_uri()

    @property
    def report_dir(self) -> Path:
        """Where ``asyncwm report`` writes."""
        return self.root / "report"

    @property
    def ledger_dir(self) -> Path:
        """JSON records of running and failed jobs."""
        return self.root / "ledger"

    def ensure(self) -> Layout:
        """Create the top-level folders (idempotent); returns ``self``."""
        for path in (self.results_dir, self.mlartifacts, self.report_dir, self.ledger_dir):
            path.mkdir(parents=True, exist_ok=True)
        (self.root / "artifacts").mkdir(parents=True, exist_ok=True)
        return self
