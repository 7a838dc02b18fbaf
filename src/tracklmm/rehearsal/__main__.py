"""python -m tracklmm.rehearsal [--work DIR]: the paper route on stand-ins (``make rehearsal``)."""

from tracklmm.rehearsal.run import main

if __name__ == "__main__":
    raise SystemExit(main())
