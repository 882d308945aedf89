"""`bubblebox-cal deploy BUNDLE --to TARGET` (and `--rollback`): put a validated bundle on the box."""
from __future__ import annotations

from bubblebox_core.arg_types import number_in

HELP = "deploy a validated bundle to the box (ssh user@host:/path or a mounted directory), or roll back"
DESCRIPTION = """\
Deploy a calibration bundle atomically: upload to a temporary name, verify its SHA-256 on the box, then
switch TARGET/active (a symlink to TARGET/bundles/NNNNNN-SHA12) by rename. The box loads TARGET/active.
Refuses FAIL and NOT_VALIDATED bundles, and WARN bundles without --force. Keeps the last --keep bundles.

  bubblebox-cal deploy demo-output/bundle --to root@box:/opt/bubblebox/calibration
  bubblebox-cal deploy --rollback --to root@box:/opt/bubblebox/calibration
  bubblebox-cal deploy BUNDLE --to /media/usb/calibration
  bubblebox-cal deploy BUNDLE --to root@newbox:/opt/bubblebox/calibration --init   (first deploy)

TARGET must already be a store (made by a first deploy with --init): a mistyped path or an unmounted medium
is refused instead of quietly receiving the bundle.
ssh runs with your configuration (~/.ssh/config, known_hosts); host keys are always verified: what ssh will
actually do (`ssh -G` with the same options) is checked first, and an option or configuration that would
accept an unknown or changed host key is refused.
Exit codes: 0 deployed, 1 refused or failed (nothing changed on the box), 2 bad input."""


def add_ssh_arguments(p):
    g = p.add_argument_group("ssh (for user@host:/path targets)")
    g.add_argument("-i", "--identity", help="private key file (ssh -i)")
    g.add_argument("-F", "--ssh-config", help="ssh configuration file (ssh -F)")
    g.add_argument("-o", "--ssh-option", action="append", default=[], metavar="OPTION",
                   help="ssh -o OPTION, repeatable (e.g. UserKnownHostsFile=FILE, Port=2222)")
    g.add_argument("--remote-python", default="python3", help="Python 3 on the box (default: python3)")
    g.add_argument("--interactive", action="store_true",
                   help="let ssh prompt for passwords/passphrases (default: BatchMode=yes)")


def ssh_options(args):
    from bubblebox_cal.bundle.deploy import SshOptions

    return SshOptions(identity=args.identity, config=args.ssh_config, options=tuple(args.ssh_option),
                      remote_python=args.remote_python, batch=not args.interactive)


def add_arguments(p):
    p.add_argument("bundle", nargs="?", help="bundle .json file or directory with bundle.json")
    p.add_argument("--to", required=True, metavar="TARGET",
                   help="user@host:/path, ssh://user@host:port/path, or a local/mounted directory")
    p.add_argument("--force", action="store_true", help="deploy a WARN bundle (never FAIL or NOT_VALIDATED)")
    p.add_argument("--keep", type=number_in(int, 1, 10000), default=5, help="bundles kept on the box (default 5)")
    p.add_argument("--rollback", action="store_true", help="re-activate the bundle active before the current one")
    p.add_argument("--init", action="store_true",
                   help="create the store at TARGET if it does not exist yet (first deploy to a new box); "
                        "without it a missing TARGET is refused")
    add_ssh_arguments(p)


def print_status(args, res: dict, headline: str | None = None) -> None:
    from bubblebox_core.cli import emit

    lines = [headline] if headline else []
    a = res.get("active")
    lines.append(f"target: {res['target']} on {res['host']}")
    if a:
        state = "intact" if a.get("intact") else f"DAMAGED: {a.get('problem')}"
        lines.append(f"active: {res['active_path']} -> bundles/{a['name']}  ({state})")
        lines.append(f"  bundle {a.get('bundle_id')}  verdict {a.get('verdict')}"
                     f"{' (forced)' if a.get('forced') else ''}  created {a.get('created_utc')}"
                     f"  deployed {a.get('deployed_utc')} by {a.get('deployed_by')}")
        if a.get("reason"):
            lines.append(f"  {a['reason']}")
        lines.append(f"  previous: {a.get('previous') or '(none: first deploy)'}")
    else:
        lines.append("active: nothing deployed")
    if res.get("entries"):
        lines.append("kept bundles:")
        for e in res["entries"]:
            lines.append(f"  {'*' if e['active'] else ' '} {e['name']}  {e.get('bundle_id')}  {e.get('verdict')}"
                         f"  {e.get('deployed_utc')}")
    emit(args, res, "\n".join(lines))


def run(args) -> int:
    import sys

    from bubblebox_cal.bundle.deploy import DeployError, DeployRefused, deploy, parse_target, rollback
    from bubblebox_core.errors import InputError

    try:
        target = parse_target(args.to)
        ssh = ssh_options(args)
        if args.keep < 1:
            raise InputError(f"--keep {args.keep}: keep at least 1 bundle on the box (default 5)")
        if args.rollback:
            if args.init:
                raise InputError("--rollback needs an existing store on --to; --init is for a first deploy")
            if args.bundle:
                raise InputError("--rollback takes no BUNDLE; it re-activates the previous bundle on --to")
            res = rollback(target, ssh)
        else:
            if not args.bundle:
                raise InputError("give the BUNDLE to deploy (or --rollback)")
            res = deploy(args.bundle, target, force=args.force, keep=args.keep, ssh=ssh, init=args.init)
    except DeployRefused as e:
        print(f"bubblebox-cal deploy: refused: {e}", file=sys.stderr)
        return 1
    except DeployError as e:
        print(f"bubblebox-cal deploy: failed: {e}", file=sys.stderr)
        return 1
    print_status(args, res, res.get("message"))
    return 0
