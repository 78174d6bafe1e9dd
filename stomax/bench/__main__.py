"""``python -m stomax.bench`` = ``stomax bench``."""
from .cli import bench_command

if __name__ == "__main__":  # pragma: no cover
    bench_command(prog_name="stomax bench")
