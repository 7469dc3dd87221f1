"""What the benchmarks record about the machine they ran on."""

import subprocess


def cpu_model():
    """The CPU model name from lscpu, or "?" where lscpu is missing."""
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "?"
