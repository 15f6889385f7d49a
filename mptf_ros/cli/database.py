"""``mptf bench database``: query latency, recall against exact search and size per entry
(the benchmark itself is :mod:`mptf_ros.bench.database`)."""

from __future__ import annotations

from pathlib import Path

import typer

from mptf_ros.bench.database import DEFAULT_MODEL

__all__ = ["register"]


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``mptf bench database``."""

    @bench.command("database")
    def bench_database(
        sizes: str = typer.Option("10000,100000,1000000", help="Comma-separated database sizes (entries)."),
        indexes: str = typer.Option("flat,ivf,hnsw", help="Comma-separated index types: flat, ivf, hnsw."),
        base: str = typer.Option(
            "synthetic",
            help="Base descriptors: 'synthetic' (model on synthetic town scans) or 'random' (clustered random unit vectors).",
        ),
        places: int = typer.Option(
            0, help="Distinct places (base descriptors) replicated to fill the database; 0: 100 synthetic or 10000 random."
        ),
        spread: float = typer.Option(
            -1.0, help="L2 distance between two visits of one place; negative: measured (synthetic) or 0.3 (random)."
        ),
        dim: int = typer.Option(256, help="Descriptor length for --base random."),
        queries: int = typer.Option(300, help="Single queries timed per index and size."),
        signature_len: int = typer.Option(360, help="Bytes of the uint8 yaw signature stored per entry (0: none)."),
        model: Path = typer.Option(DEFAULT_MODEL, help="TorchScript model for --base synthetic."),
        nprobe: int = typer.Option(32, help="IVF lists probed per query."),
        ef_search: int = typer.Option(128, help="HNSW search breadth."),
        seed: int = typer.Option(0, help="Random seed."),
    ) -> None:
        """Query latency (1 FAISS thread, single queries), recall@1 against exact search and bytes per entry.

        Examples:

          mptf bench database --base random --sizes 10000,100000

          mptf bench database --indexes flat,ivf --sizes 1000000
        """
        from mptf_ros.bench.database import HEADER, clustered_base, run_benchmark, synthetic_base

        base_was_random = base == "random"
        size_list = [int(s) for s in sizes.split(",") if s.strip()]
        kinds = [k.strip() for k in indexes.split(",") if k.strip()]
        from mptf_ros.database import INDEX_TYPES

        bad = [k for k in kinds if k not in INDEX_TYPES]
        if bad or not size_list or min(size_list) < 1:
            raise typer.BadParameter(f"indexes must be among {INDEX_TYPES} and sizes positive; got {indexes!r}, {sizes!r}")
        if base == "synthetic":
            places = places or 100
            try:
                vecs, measured, what = synthetic_base(places, model, seed)
            except Exception as err:  # the world or model may be missing or broken: say so and go on
                typer.echo(f"notice: synthetic base unavailable ({type(err).__name__}: {err}); using --base random")
                base = "random"
            else:
                use = measured if spread < 0 else spread
                typer.echo(f"base: {places} places from {what}; revisit spread measured {measured:.3f}, used {use:.3f}")
        if base == "random":
            places = places if places > 0 and base_was_random else 10000
            vecs = clustered_base(places, dim, seed)
            use = 0.3 if spread < 0 else spread
            typer.echo(f"base: {places} clustered random places, dim {dim}; spread {use:.3f}")
        elif base != "synthetic":
            raise typer.BadParameter(f"--base must be 'synthetic' or 'random', got {base!r}")
        typer.echo(HEADER)
        run_benchmark(size_list, kinds, vecs, use, queries, signature_len, seed, typer.echo, nprobe=nprobe, ef_search=ef_search)
