"""The render stage service: thin wiring around services.stage (configuration: EGOAVATAR_* env)."""

from services.stage import main as serve_stage


def main() -> None:
    serve_stage("render")


if __name__ == "__main__":
    main()
