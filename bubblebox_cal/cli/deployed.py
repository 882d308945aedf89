"""`bubblebox-cal deployed --on TARGET`: what is active on the box, and is it intact."""
from __future__ import annotations

HELP = "show the bundle active on the box (ssh user@host:/path or a directory) and the ones kept"
DESCRIPTION = """\
Show TARGET/active, its verdict and deploy record, and re-check its SHA-256 on the box.
Exit codes: 0 an intact bundle is active, 1 nothing active or the active bundle is damaged, 2 bad input."""


def add_arguments(p):
    from bubblebox_cal.cli.deploy import add_ssh_arguments

    p.add_argument("--on", required=True, metavar="TARGET", help="user@host:/path or a directory")
    add_ssh_arguments(p)


def run(args) -> int:
    import sys

    from bubblebox_cal.bundle.deploy import DeployError, deployed, parse_target
    from bubblebox_cal.cli.deploy import print_status, ssh_options

    try:
        res = deployed(parse_target(args.on), ssh_options(args))
    except DeployError as e:
        print(f"bubblebox-cal deployed: {e}", file=sys.stderr)
        return 1
    print_status(args, res)
    a = res.get("active")
    return 0 if a and a.get("intact") else 1
