"""A prep run, as the driver leads it: plan -> blocks -> finalise.

1. **Plan** (`kitti_xmodal.prep.plan`): open every sequence through its reader, fingerprint the
   inputs, and open the store: new, resumed (same signature) or refused (another signature,
   unless ``overwrite``; a resumed or finished store also has its inputs checked against the
   recorded digests, `kitti_xmodal.prep.inputs.check_inputs_unchanged`).
2. **Frame blocks** (workers, `kitti_xmodal.prep.tasks.run_frame_task`): each block of
   ``frames_per_block`` frames writes its frame arrays and input record, keeps each frame's
   geometry in the scratch beside the store (`kitti_xmodal.prep.scratch`), then writes its
   done-mask element.
3. **Pairs** (driver): mine every (t1, t2) within ``max_distance`` among the frames that loaded
   (so pairs never point at a skipped frame), sorted by (t1, t2), and write the pair index arrays.
4. **Pair blocks** (workers, `kitti_xmodal.prep.tasks.run_pair_task`): each block of
   ``pairs_per_block`` pairs writes ``visible_columns``, ``view_similarity`` and the
   correspondence chunks it owns.
5. **Finalise** (driver): check every done-mask, record counts and skipped frames, remove the
   scratch, then write the completion flag, then consolidated metadata. A store left complete without consolidated
   metadata is finalised again by the rerun.

``PrepRun.run`` is these steps, one method each. ``repair`` withdraws the completion flag first,
rewrites the driver's arrays, and before steps 2 and 4 marks the blocks owning a bad or missing
chunk as not done (data_spec.md §7), so the steps recompute exactly those.

No step holds more than a few blocks in memory, so peak memory does not grow with the length of
a sequence; only the per-pair index (a few bytes per pair) lives in the driver.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ..config import PrepConfig
from ..errors import InputError, StoreError
from ..progress import Bars
from ..store import schema, writer
from . import scratch
from .inputs import check_inputs_unchanged
from .options import PrepOptions, PrepResult
from .plan import SIGNATURE_ARRAY, SIGNATURE_FREE, Plan, SequencePlan, make_plan, make_reader, mine
from .tasks import FrameTask, PairTask, load_frame, run_frame_task, run_pair_task, warm_pair_kernels


def prepare(root, seqs, out, config: PrepConfig = PrepConfig(), options: PrepOptions = PrepOptions()) -> PrepResult:
    """Prepare the label store ``out`` for sequences ``seqs`` of the folder ``root``, read by the
    reader of ``options.layout`` (KITTI's by default; `PrepOptions` lists every option).

    Resumes an interrupted run of the same signature (settings, inputs, toolkit version), returns
    at once for a finished one, and refuses a store made otherwise unless ``options.overwrite``.
    Returns the store's path and what the run did (`PrepResult`: its state, timings and, with
    ``repair``, what was found and recomputed).
    """
    t_start = time.perf_counter()
    if isinstance(seqs, str):
        seqs = [seqs]
    plan = make_plan(root, [str(s) for s in seqs], out, config, options)
    if options.repair and writer.read_root_attrs(plan.out) is None:
        raise StoreError(f"{plan.out}: no label store here to repair")
    with _driver_lock(plan.out):
        return PrepRun(plan, options, t_start).run()


class PrepRun:
    """One driver run over a plan: open the store, frame blocks, pair index, pair blocks, finalise.

    Each step is one method, in the order the store is written (module docstring); ``repair``
    adds a verification of the chunks each step owns before the step runs.
    """

    def __init__(self, plan: Plan, options: PrepOptions, t_start: float):
        self.plan, self.cfg, self.out = plan, plan.config, plan.out
        self.options, self.overwrite, self.repair = options, options.overwrite, options.repair
        self.keep_geometry = bool(options.keep_geometry)
        self.stats: dict[str, Any] = {}
        self.t_start = t_start
        self.cfg_dict = self.cfg.to_dict()
        self.groups: dict[str, Any] = {}
        self.counts: dict[str, tuple[int, int, int]] = {}
        self.pair_results: list[dict[str, Any]] = []
        self.found: list[str] = []  # repair: the bad or missing chunks, one line each
        self.redone: dict[str, dict[str, list[int]]] = {}
        self.fresh_pairs: set[str] = set()  # repair: sequences whose pair arrays were made afresh

    def run(self) -> PrepResult:
        from .executors import make_executor

        state = self._open_store()
        if state == "complete":
            return PrepResult(self.out, self.stats)
        opts = self.options
        self.executor = make_executor(opts.workers, opts.dask_address, opts.dask_client)
        # A cluster's workers run in folders of their own: a relative path would name other files
        # there, so the driver resolves every path it sends (local workers share its folder).
        self.remote = self.executor.name == "dask"
        self.task_out = str(self.out.absolute() if self.remote else self.out)
        self.stats["frames_s"] = self.stats["pairs_s"] = 0.0
        try:
            with Bars(opts.progress) as self.bars:
                # One batch of sequences after another, so that the scratch holds one batch at a
                # time; short sequences share a batch, so that their few blocks keep every worker busy.
                for batch in sequence_batches(self.plan.sequences, self.cfg.frames_per_block * BATCH_BLOCKS):
                    self._frame_blocks(batch)
                    self._pairs(batch)
                    self._pair_blocks(batch)
                    for sp in batch:
                        scratch.remove(self.out, sp.name)
        finally:
            self.executor.close()
        self._finalise()
        return PrepResult(self.out, self.stats)

    # ------------------------------------------------------------------------------ init
    def _open_store(self) -> str:
        plan = self.plan
        # A finished store under other array libraries stays what it is (nothing is added to it); only
        # a resume would mix blocks computed two ways.
        root_group, state = writer.open_for_writing(
            self.out, plan.signature, self.overwrite, ignore=SIGNATURE_FREE, ignore_if_complete=SIGNATURE_ARRAY
        )
        if state != "new" and (self.repair or root_group.attrs.get(schema.REPAIR_ATTR)):
            self._restore_metadata()  # first: the input check below reads the sequence groups
        damaged: list[str] = []
        if state != "new":
            damaged = check_inputs_unchanged(plan, root_group, complete=state == "complete")
        else:
            scratch.remove(self.out)  # one left beside a store deleted by hand is not this run's
        self.stats.update({"state": state, "plan_s": time.perf_counter() - self.t_start})
        if state != "new" and root_group.attrs.get(schema.REPAIR_ATTR):
            self.repair = True  # a repair cut short: only a repair may finish it
        if damaged and not self.repair:
            self._repair_bookkeeping(root_group, state, damaged)
        if self.repair:
            writer.begin_repair(self.out)  # before any change: a crash part way leaves it to the rerun
            state = self.stats["state"] = "repair"
        if state == "complete":
            return state
        self.groups = {
            sp.name: writer.init_sequence(root_group, sp.name, sp.attrs, self.cfg, sp.frame_ids, sp.poses)
            for sp in plan.sequences
        }
        if self.repair:
            for sp in plan.sequences:
                g = self.groups[sp.name]
                missing = [n for n in (*[a.name for a in schema.FRAME_ARRAYS], schema.DONE_FRAMES) if n not in g]
                if missing:
                    raise StoreError(
                        f"{self.out}: sequence {sp.name}: arrays {', '.join(missing)} are gone (metadata "
                        f"lost); --repair recomputes chunks, not arrays: prepare again with --overwrite"
                    )
                writer.write_frame_index(g, sp.frame_ids, sp.poses)
        return state

    def _repair_bookkeeping(self, root_group, state: str, damaged: list[str]) -> None:
        """A store whose record of its own blocks (which frames loaded, what they read, which
        blocks are done) is damaged goes on as a repair, which recomputes the owning blocks: a
        plain resume would trust rows it cannot read, and a finished store would stay broken.

        A finished store made under other array libraries cannot be mended in place, since the
        recomputed blocks would differ from the others (`SIGNATURE_ARRAY`).
        """
        if state == "complete":
            old = writer.comparable_signature(root_group.attrs.get("signature"), SIGNATURE_FREE)
            if old != writer.comparable_signature(self.plan.signature, SIGNATURE_FREE):
                raise StoreError(
                    f"{self.out}: {damaged[0]}, and the store was made under other library versions "
                    f"({writer.describe_difference(old, writer.comparable_signature(self.plan.signature, SIGNATURE_FREE))}),"
                    f" so its blocks cannot be recomputed to match; prepare it again with --overwrite"
                )
        self.stats["repair_cause"] = list(damaged)
        self.repair = True

    def _worker_args(self, sp: SequencePlan) -> dict[str, Any]:
        """The reader arguments a task carries: absolute paths for a cluster (`run`)."""
        if not self.remote:
            return sp.reader_args
        args = dict(sp.reader_args)
        for key in ("root", "poses"):
            if args.get(key) is not None:
                args[key] = str(Path(args[key]).absolute())
        return args

    # ---------------------------------------------------------------------- frame blocks
    def _frame_blocks(self, sequences: list[SequencePlan], scan: bool = True) -> None:
        """The frame blocks of ``sequences``, in one go: they are independent.

        A repair first redoes the blocks owning a bad, missing or misplaced chunk (``scan``),
        then the blocks whose values still do not hold (`_unmark_values`), once.
        """
        t0 = time.perf_counter()
        tasks, bar = [], {}
        for sp in sequences:
            g = self.groups[sp.name]
            if self.repair and scan:
                self._unmark(sp.name, g, ("frame",))
            done = writer.done_blocks(g, schema.DONE_FRAMES)
            todo = [int(b) for b in np.flatnonzero(~done)]
            bar[sp.name] = self.bars.add(f"frames {sp.name}", total=len(done), completed=int(done.sum()))
            # One frame block per task: frame blocks share nothing, and small tasks end the
            # phase evenly across workers.
            tasks.extend(
                FrameTask(
                    self.task_out,
                    sp.name,
                    self._worker_args(sp),
                    self.cfg_dict,
                    sp.raw_image_size,
                    [b],
                    self.plan.skip_bad,
                    self.keep_geometry,
                )
                for b in todo
            )
        for res in self.executor.map_unordered(run_frame_task, tasks):
            self.bars.advance(bar[res["seq"]], len(res["blocks"]))
        self.stats["frames_s"] += time.perf_counter() - t0
        if self.repair and scan:
            again = [sp for sp in sequences if self._unmark_values(sp.name, ("frame",))]
            if again:
                self._frame_blocks(again, scan=False)

    # ------------------------------------------------------------------------------ pairs
    def _pairs(self, sequences: list[SequencePlan]) -> None:
        """Mine the pairs among the frames that loaded and write the pair index (driver only)."""
        for sp in sequences:
            g = self.groups[sp.name]
            ok = np.asarray(g["frame_ok"][:], dtype=bool)
            if schema.DONE_PAIRS not in g:
                writer.init_pairs(g, self.cfg, *mine(sp.poses, ok, self.cfg))
            elif self.repair:
                pairs, dist, corr_pair = mine(sp.poses, ok, self.cfg)
                if (g["pairs"].shape[0], g["corr_pair"].shape[0]) != (len(pairs), len(corr_pair)):
                    # The frames that loaded differ from those the pair arrays were made for:
                    # every pair block is stale, so the pair arrays start afresh.
                    del g[schema.DONE_PAIRS]
                    writer.init_pairs(g, self.cfg, pairs, dist, corr_pair)
                    self.fresh_pairs.add(sp.name)  # the inventory's pair chunks are of the old arrays
                else:
                    writer.write_pair_index(g, pairs, dist, corr_pair)
            self.counts[sp.name] = (int(ok.sum()), int(g["pairs"].shape[0]), int(g["corr_pair"].shape[0]))

    # ----------------------------------------------------------------------- pair blocks
    def _pair_blocks(self, sequences: list[SequencePlan], scan: bool = True) -> None:
        """The pair blocks of ``sequences``; a repair redoes blocks as `_frame_blocks` does."""
        t0 = time.perf_counter()
        if self.executor.workers > 1 and not getattr(self, "_warmed", False):
            # In a fresh checkout every worker would compile all the pair kernels itself (~25 s);
            # one group each, side by side, and each then loads the other's from Numba's cache.
            list(self.executor.map_unordered(warm_pair_kernels, ["correspondences", "visibility"]))
            self._warmed = True
        tasks, bar = [], {}
        for sp in sequences:
            g = self.groups[sp.name]
            owners = schema.corr_chunk_owners(np.asarray(g["corr_pair"][:]), self.cfg)
            if self.repair and scan:
                self._unmark(sp.name, g, ("pair", "corr"))
            owned: dict[int, list[int]] = {}
            for c, b in enumerate(owners.tolist()):
                owned.setdefault(int(b), []).append(c)
            done = writer.done_blocks(g, schema.DONE_PAIRS)
            todo = [int(b) for b in np.flatnonzero(~done)]
            bar[sp.name] = self.bars.add(f"pairs  {sp.name}", total=len(done), completed=int(done.sum()))
            for run in _runs(todo, self.executor.workers):
                tasks.append(
                    PairTask(
                        self.task_out,
                        sp.name,
                        self._worker_args(sp),
                        self.cfg_dict,
                        sp.raw_image_size,
                        run,
                        {b: owned.get(b, []) for b in run},
                        self.options.frame_cache,
                        self.keep_geometry,
                    )
                )
        for res in self.executor.map_unordered(run_pair_task, tasks):
            self.pair_results.append(res)
            self.bars.advance(bar[res["seq"]], len(res["blocks"]))
        self.stats["pairs_s"] += time.perf_counter() - t0
        if self.repair and scan:
            again = [sp for sp in sequences if self._unmark_values(sp.name, ("pair", "corr"))]
            if again:
                self._pair_blocks(again, scan=False)

    # -------------------------------------------------------------------------- finalise
    def _finalise(self) -> None:
        """Check every done-mask, record counts and skipped frames, then complete and consolidate."""
        t0 = time.perf_counter()
        final = {}
        for sp in self.plan.sequences:
            g = self.groups[sp.name]
            for mask in schema.DONE_ARRAYS:
                d = writer.done_blocks(g, mask)
                if not d.all():
                    raise StoreError(
                        f"{self.out}: sequence {sp.name}: {int((~d).sum())} blocks of {mask} not done after the run"
                    )
            n_ok, P, Q = self.counts[sp.name]
            final[sp.name] = {
                "counts": {
                    "frames": sp.n_frames,
                    "frames_ok": n_ok,
                    "frames_skipped": sp.n_frames - n_ok,
                    "pairs": P,
                    "corr_pairs": Q,
                },
                "skipped_frames": _skip_reasons(sp, g, self.cfg),
            }
        # Before the completion flag: a complete store never holds the scratch.
        scratch.remove(self.out)
        writer.finalise(self.out, final)
        self.stats.update(
            {
                "finalise_s": time.perf_counter() - t0,
                "total_s": time.perf_counter() - self.t_start,
                "frames_computed_in_pair_blocks": sum(r["frames_computed"] for r in self.pair_results),
                "frames_kept_for_pair_blocks": sum(r.get("frames_kept", 0) for r in self.pair_results),
                "executor": self.executor.name,
                "workers": self.executor.workers,
            }
        )
        if self.repair:
            self.stats["repair"] = {"problems": list(self.found), "recomputed": self.redone}
            self._verify_repair()

    # ---------------------------------------------------------------------------- repair
    def _unmark(self, seq: str, g, families: tuple[str, ...]) -> list[int]:
        """Mark the blocks owning a bad or missing chunk of ``families`` as not done, and drop those
        blocks' chunks; returns the blocks.

        Every chunk of a redone block is removed, not only the bad one, so the block is written
        afresh (a partial last chunk would otherwise be merged into bytes that do not decode).
        """
        from ..store.chunks import scan_sequence

        group_dir = self.out / schema.group_path(seq)
        mask = schema.DONE_MASK_OF[families[0]]
        inventory = g.attrs.get(schema.INVENTORY_ATTR)
        if not isinstance(inventory, dict) or (mask == schema.DONE_PAIRS and seq in self.fresh_pairs):
            inventory = None
        problems = scan_sequence(g, group_dir, self.cfg, families, inventory=inventory)
        self.found.extend(f"sequence {seq}: {p}" for p in problems)
        # A bad done-mask element is its own block; worker chunks name theirs. (Driver arrays were
        # rewritten from the plan before this scan, so any problem there would be a new fault.)
        blocks = sorted(
            {p.owner[1] for p in problems if p.owner is not None} | {p.chunk for p in problems if p.array == mask}
        )
        self.redone.setdefault(seq, {})["frame_blocks" if mask == schema.DONE_FRAMES else "pair_blocks"] = blocks
        self._drop_blocks(seq, g, families, blocks)
        return blocks

    def _unmark_values(self, seq: str, families: tuple[str, ...]) -> list[int]:
        """After the chunk repair of ``families``: mark the blocks whose values do not hold (a
        view_similarity that does not follow from visible_columns, say) as not done, so that
        they are recomputed too; returns them."""
        from ..store.check import block_value_problems

        g = self.groups[seq]
        mask = schema.DONE_MASK_OF[families[0]]
        found = [(m, b, msg) for m, b, msg in block_value_problems(g, self.cfg, (families[0],)) if m == mask]
        self.found.extend(f"sequence {seq}: {msg}" for _, _, msg in found)
        blocks = sorted({b for _, b, _ in found})
        key = "frame_blocks" if mask == schema.DONE_FRAMES else "pair_blocks"
        redone = self.redone.setdefault(seq, {})
        redone[key] = sorted(set(redone.get(key, [])) | set(blocks))
        self._drop_blocks(seq, g, families, blocks)
        return blocks

    def _drop_blocks(self, seq: str, g, families: tuple[str, ...], blocks: list[int]) -> None:
        """Mark ``blocks`` not done, then remove every chunk they write."""
        from ..store.chunks import delete_chunk

        if not blocks:
            return
        group_dir = self.out / schema.group_path(seq)
        mask = schema.DONE_MASK_OF[families[0]]
        writer.set_done(g, mask, blocks, False)  # first: a crash from here on leaves them to redo
        corr_pair = np.asarray(g["corr_pair"][:]) if "corr" in families else None
        for spec in schema.ARRAYS:
            if spec.family not in families or spec.writer != "worker":
                continue
            arr = g[spec.name]
            n_chunks = schema.n_blocks(arr.shape[0], arr.shards[0] if arr.shards else arr.chunks[0])
            owners = schema.chunk_owners(spec, self.cfg, n_chunks, corr_pair)
            for c in np.flatnonzero(np.isin(owners, blocks)).tolist():
                delete_chunk(arr, group_dir / spec.name, c)

    def _restore_metadata(self) -> None:
        """Rewrite lost or garbled ``zarr.json`` files (`store.metadata.restore`). A pair or
        correspondence array nothing could restore takes the pair done-mask with it, so that the
        pair arrays are made afresh and every pair block recomputed."""
        import shutil

        from ..store import metadata

        plans = {sp.name: (sp.attrs, self.cfg, sp.n_frames) for sp in self.plan.sequences}
        self.found.extend(metadata.restore(self.out, plans))
        for sp in self.plan.sequences:
            seq_dir = self.out / schema.group_path(sp.name)
            lost = [
                a.name
                for a in (*schema.PAIR_ARRAYS, *schema.CORR_ARRAYS)
                if metadata.read_node(seq_dir / a.name)[0] is None
            ]
            if lost and (seq_dir / schema.DONE_PAIRS).is_dir():
                shutil.rmtree(seq_dir / schema.DONE_PAIRS)
                self.found.append(f"sequence {sp.name}: {', '.join(lost)} not restorable; the pair arrays start afresh")

    def _verify_repair(self) -> None:
        """A repair ends in a store that passes ``--check``, or says what it could not repair."""
        from ..store.check import check_store

        left = check_store(self.out)
        self.stats["repair"]["remaining"] = left
        if left:
            more = f" (and {len(left) - 1} more)" if len(left) > 1 else ""
            raise StoreError(
                f"{self.out}: --repair could not repair {len(left)} problem(s): {left[0]}{more}; "
                f"`xmodal-info --check {self.out}` lists them"
            )


#: Frame blocks a batch of short sequences gathers (`sequence_batches`): 16 blocks of 64 frames,
#: about 1 GB of scratch at KITTI's size.
BATCH_BLOCKS = 16


def sequence_batches(sequences: list[SequencePlan], frames: int) -> list[list[SequencePlan]]:
    """Consecutive sequences in batches of at most ``frames`` frames; a longer sequence is a batch
    of its own, so a KITTI run still holds one sequence's scratch at a time.

    Sixteen 60-frame towns, prepared one by one, had one frame block and one pair block each, so
    one of two workers waited throughout: the demo's 960 training frames took 36.6 s, against
    22.2 s in one batch (2-core AMD EPYC). The store is the same whichever way the blocks are
    grouped: each block writes its own chunks.
    """
    batches: list[list[SequencePlan]] = []
    size = 0
    for sp in sequences:
        if not batches or size + sp.n_frames > frames:
            batches.append([])
            size = 0
        batches[-1].append(sp)
        size += sp.n_frames
    return batches


def _runs(blocks: list[int], workers: int) -> list[list[int]]:
    """Group consecutive pair blocks into tasks, largest first ("guided" scheduling).

    A run of consecutive blocks meets one process's frame cache, so only its first block loads
    its whole working set; shrinking runs towards the end keep the last worker from finishing
    alone while the others idle. Inline, one block per task (the cache is shared anyway).
    """
    if workers <= 1:
        return [[b] for b in blocks]
    runs: list[list[int]] = []
    i = 0
    while i < len(blocks):
        size = max(1, (len(blocks) - i) // (2 * workers))
        run = [blocks[i]]
        i += 1
        while i < len(blocks) and len(run) < size and blocks[i] == run[-1] + 1:
            run.append(blocks[i])
            i += 1
        runs.append(run)
    return runs


@contextmanager
def _driver_lock(out: Path):
    """One driver per store: a second one would create arrays under the first one's workers.

    The lock is an OS lock (``flock``) on ``STORE.lock``, beside the store (not in it, so zarr
    never sees it), taken atomically and held on the open file for the whole run: the kernel
    drops it when the driver exits in any way, kill -9 included, so a lock file left behind is
    never stale, and no read-then-delete race can admit two drivers. The file holds the holder's
    host and pid for the message only. After taking the lock the driver checks that the path
    still names the file it locked (a finishing driver unlinks it), else it locks again.

    The lock belongs to the store, not to the name it was reached by: it lies beside the real
    path (symlinks resolved), so a second driver through a symlink meets the same lock.
    """
    import fcntl
    import os
    import socket

    real = Path(os.path.realpath(out))
    lock = real.with_name(real.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.read(fd, 256).decode(errors="replace").strip() or "pid unknown"
            finally:
                os.close(fd)
            raise StoreError(
                f"{out}: another xmodal-prep ({holder}) is writing this store; wait for it to "
                f"finish (its lock is {lock})"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # locked a file that its holder unlinked on the way out: take the new one
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{socket.gethostname()} {os.getpid()}".encode())
        yield
    finally:
        try:
            lock.unlink(missing_ok=True)  # while still holding the lock, so no one holds the unlinked file alone
        finally:
            os.close(fd)


def _skip_reasons(sp: SequencePlan, g, cfg: PrepConfig) -> list[dict[str, Any]]:
    """Why each skipped frame was skipped, found again by loading it (bad frames are few).

    Re-deriving the reason keeps workers from writing attributes, and survives a resumed run.
    """
    ok = np.asarray(g["frame_ok"][:], dtype=bool)
    bad_rows = np.flatnonzero(~ok)
    if len(bad_rows) == 0:
        return []
    reader = make_reader(sp.reader_args)
    out = []
    for row in bad_rows.tolist():
        try:
            load_frame(reader, row, cfg, sp.raw_image_size)[0]
            reason = "input could not be read during the run but loads now (changed while running?)"
        except InputError as exc:
            reason = str(exc)
        out.append({"row": int(row), "frame_id": int(sp.frame_ids[row]), "reason": reason})
    return out
