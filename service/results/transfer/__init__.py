"""An experiment as a folder, and back: ``casrl export`` / ``casrl import``.

A study runs for hours on several machines and must outlive any one store.  An export
holds everything the figures and the claims table are computed from, in plain files
that diff well in git:

    experiment.json   the manifest: format, version, the experiment row, counts, and the
                      SHA-256 of every other file (written last: a folder without it is
                      an export that did not finish)
    spec.yaml         the experiment spec, ready for ``casrl submit``
    jobs.json         every job: id, env, method, seed, run key, RunSpec, resolved
                      configuration, status, attempts, error, summary, times
    metrics.csv       every metric row, in the service's export format (service.results.exports)
    episodes.csv      every episode's context parameters (job_id, phase, episode, cell, params)
    checkpoints/      optional (--checkpoints): the newest checkpoint of every unfinished
                      job, so another machine resumes it instead of starting over
    superseded_metrics.csv, superseded_episodes.csv
                      only when a diverged replay mended a job's record
                      (service.core.mending): the rows it moved to the archive, with
                      the mend, the attempt that wrote them and the one that replaced
                      them.  Their presence says the record was mended (manifest
                      version 2); an export without them is version 1, as before

An import loads that folder into any store (SQLite or PostgreSQL) in one transaction,
idempotently: experiment and job rows keep their ids (job ids are digests of the
experiment id, env, method and seed), metric and episode rows are inserted with
``ON CONFLICT DO NOTHING`` on their unique keys, so importing twice changes nothing and
importing a later export of the same experiment adds only what is new.  A job that was
queued or running when it was exported has no execution in the new store: it is
imported as cancelled, and submitting the spec again (or ``POST /jobs/{id}/retry``)
resumes it from its checkpoint.

An export is input from elsewhere, so an import trusts nothing in it:

* an uploaded archive is unpacked under caps on its total size and member count
  (``CASRL_IMPORT_MAX_BYTES``, ``CASRL_IMPORT_MAX_MEMBERS``), counted while it streams,
  plain files and folders only; past a cap it stops and removes what it wrote;
* the manifest may list only the files an export holds, as paths inside its folder (no
  ``..``, no absolute path, no link), and no message says whether a path outside exists;
* the experiment's spec and every job's RunSpec and configuration pass the very checks
  ``POST /experiments`` applies (``ExperimentSpec``, ``check_configs``), a 422 naming the
  field otherwise;
* a checkpoint is imported only if the library reads it (``casrl.checkpoint.decode_state``:
  its checksum, and tensors and plain data only, never unpickled code); one it refuses is
  left out, named in the result's notes.
"""

from service.results.transfer.archive import DEFAULT_IMPORT_MAX_BYTES, DEFAULT_IMPORT_MAX_MEMBERS, MAX_ARCHIVE_BYTES, pack, unpack
from service.results.transfer.checks import check_configs
from service.results.transfer.layout import FORMAT, MANIFEST, VERSION, ArchiveTooLarge, ExportError
from service.results.transfer.loading import ImportResult, import_export
from service.results.transfer.reading import Export, open_export, read_manifest
from service.results.transfer.writing import export_experiment

__all__ = [
    "DEFAULT_IMPORT_MAX_BYTES", "DEFAULT_IMPORT_MAX_MEMBERS", "FORMAT", "MANIFEST", "MAX_ARCHIVE_BYTES", "VERSION",
    "ArchiveTooLarge", "Export", "ExportError", "ImportResult", "check_configs", "export_experiment", "import_export",
    "open_export", "pack", "read_manifest", "unpack",
]
