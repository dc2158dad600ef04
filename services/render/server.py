"""The render stage service: thin wiring around egoavatar.pipeline (configuration: EGOAVATAR_* env)."""

from egoavatar.pipeline.service import main

if __name__ == "__main__":
    main("render")
