"""The command line of tools/ and studies/: bad input is one `error: ...` line on stderr and exit status 2.

    if __name__ == "__main__":
        cli.run(main, Args)  # main(tyro.cli(Args)): its int is the exit status; a ValueError or OSError, one line

(The training scripts have the same rule from experiment.py.)
"""

import sys


def fail(message) -> None:
    """One `error: ...` line on stderr (the message's whitespace squeezed: one line whatever it holds), exit 2."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    sys.exit(2)


def run(main, args_class=None, errors: tuple = (ValueError, OSError)) -> None:
    """A tool's whole life: ``main(tyro.cli(args_class))``, or ``main()`` when it reads its own command line; an
    int it returns is the exit status (anything else: 0), and bad input, one of ``errors`` raised inside, is one
    `error:` line and exit 2."""
    try:
        if args_class is None:
            status = main()
        else:
            import tyro

            status = main(tyro.cli(args_class))
    except errors as e:
        fail(e)
    sys.exit(status if isinstance(status, int) else 0)
