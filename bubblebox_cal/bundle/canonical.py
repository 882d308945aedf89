"""Canonical JSON (RFC 8785, JSON Canonicalization Scheme) and the bundle's content SHA-256.

Standard library only, no package imports: this file is also sent verbatim to the box by `deploy` (see
store.py), where it verifies an uploaded bundle before it is activated.

The checksum of a bundle is SHA-256 over the RFC 8785 serialization of the whole document without its
top-level `checksum` member, so any tool in any language with a JCS library can recompute it.
"""
import decimal
import hashlib
import json
import math

CHECKSUM_FIELD = "checksum"
CANONICALIZATION = "RFC8785"


def _number(v):
    """ECMAScript Number::toString of a double (what RFC 8785 prescribes), from Python's shortest repr."""
    if isinstance(v, bool):
        return "true" if v else "false"
    v = float(v)
    if not math.isfinite(v):
        raise ValueError("canonical JSON: NaN and infinity are not allowed")
    if v == 0:
        return "0"
    sign = "-" if v < 0 else ""
    d = decimal.Decimal(repr(abs(v))).normalize()
    _, digits, exp = d.as_tuple()
    s = "".join(map(str, digits))
    k = len(s)
    n = k + exp  # value = 0.s * 10^n
    if k <= n <= 21:
        out = s + "0" * (n - k)
    elif 0 < n <= 21:
        out = s[:n] + "." + s[n:]
    elif -6 < n <= 0:
        out = "0." + "0" * (-n) + s
    else:
        e = n - 1
        out = (s[0] + ("." + s[1:] if k > 1 else "")) + "e" + ("+" if e >= 0 else "-") + str(abs(e))
    return sign + out


def _encode(o, out):
    if o is None:
        out.append("null")
    elif o is True:
        out.append("true")
    elif o is False:
        out.append("false")
    elif isinstance(o, str):
        out.append(json.dumps(o, ensure_ascii=False))
    elif isinstance(o, (int, float)):
        out.append(_number(o))
    elif isinstance(o, dict):
        for k in o:
            if not isinstance(k, str):
                raise ValueError(f"canonical JSON: object keys must be strings, got {k!r}")
        out.append("{")
        # RFC 8785 sorts members by the UTF-16 code units of their names
        for i, k in enumerate(sorted(o, key=lambda s: s.encode("utf-16-be"))):
            if i:
                out.append(",")
            out.append(json.dumps(k, ensure_ascii=False))
            out.append(":")
            _encode(o[k], out)
        out.append("}")
    elif isinstance(o, (list, tuple)):
        out.append("[")
        for i, x in enumerate(o):
            if i:
                out.append(",")
            _encode(x, out)
        out.append("]")
    else:
        raise ValueError(f"canonical JSON: cannot encode {type(o).__name__}")


def canonical_bytes(obj):
    """RFC 8785 canonical UTF-8 bytes of a JSON value (dict/list/str/int/float/bool/None)."""
    out = []
    _encode(obj, out)
    return "".join(out).encode("utf-8")


def content_sha256(doc):
    """Hex SHA-256 of the canonical form of `doc` without its top-level `checksum` member."""
    body = {k: v for k, v in doc.items() if k != CHECKSUM_FIELD}
    return hashlib.sha256(canonical_bytes(body)).hexdigest()


def checksum_problem(doc):
    """None if `doc`'s embedded checksum matches its content, else a sentence saying what is wrong."""
    c = doc.get(CHECKSUM_FIELD)
    if not isinstance(c, dict) or not isinstance(c.get("sha256"), str):
        return "it has no checksum.sha256 field"
    if c.get("canonicalization", CANONICALIZATION) != CANONICALIZATION:
        return f"checksum.canonicalization is {c.get('canonicalization')!r}; only {CANONICALIZATION} is known"
    try:
        actual = content_sha256(doc)
    except (ValueError, TypeError) as e:  # NaN/Infinity or a value JSON cannot hold: never sealed like this
        return "its content cannot be canonicalized (%s): the file was corrupted or edited" % e
    if actual != c["sha256"].lower():
        return (f"its content SHA-256 is {actual} but checksum.sha256 says {c['sha256']}: the file was "
                "corrupted or edited after it was written")
    return None
