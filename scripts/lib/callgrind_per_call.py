#!/usr/bin/env python3
"""Instructions per RPC from a callgrind profile of `handmodel serve` or `loadgen` (used by
scripts/fkcost.sh).

    callgrind_per_call.py PROFILE [--part NAME=REGEX ...] [--minus NAME=REGEX ...]

Prints one JSON object: the profile's total instructions (Ir), the RPCs it saw and the total per
RPC, plus for each --part the inclusive instructions per RPC of the functions whose name matches
REGEX (summed over their calls from functions that do not match it, so recursion and nested
matches are not counted twice). A --minus with the same NAME takes away what those functions
spend in direct calls to the functions matching its REGEX (e.g. a tower layer less the inner
service it calls).

An RPC is one `h2::proto::streams::send::Send::send_headers` call: the server sends one header
block per answer, the client one per request (trailers go another way). The count is read from
the profile, so it needs no agreement between the load tool's clock and the instrumentation
window.
"""

import argparse
import json
import re
import sys

RPC_MARKER = "h2::proto::streams::send::Send::send_headers"
NAME = re.compile(r"\((\d+)\)(?: (.*))?")


class Profile:
    def __init__(self, path):
        self.names = {}
        self.total = 0
        # (caller, callee) -> calls and inclusive cost of those calls.
        self.calls = {}
        self.inclusive = {}
        self._read(path)

    def _name(self, token):
        m = NAME.match(token)
        if not m:
            return token
        ident, text = m.group(1), m.group(2)
        if text:
            self.names[ident] = text
        return self.names.get(ident, ident)

    def _read(self, path):
        fn = callee = None
        pending_calls = None
        with open(path, errors="replace") as f:
            for line in f:
                if line.startswith("fn="):
                    fn = self._name(line[3:].strip())
                    pending_calls = None
                elif line.startswith("cfn="):
                    callee = self._name(line[4:].strip())
                elif line.startswith("calls="):
                    pending_calls = int(line[6:].split()[0])
                elif line[:1].isdigit() or line[:1] in "+-*":
                    parts = line.split()
                    if len(parts) < 2:
                        continue
                    cost = int(parts[1])
                    if pending_calls is not None:
                        key = (fn, callee)
                        self.calls[key] = self.calls.get(key, 0) + pending_calls
                        self.inclusive[key] = self.inclusive.get(key, 0) + cost
                        pending_calls = None
                    else:
                        self.total += cost

    def calls_to(self, name):
        return sum(n for (_, callee), n in self.calls.items() if callee == name)

    def inclusive_of(self, pattern):
        """Inclusive cost of the functions matching `pattern`, entered from outside them."""
        rx = re.compile(pattern)
        return sum(
            cost
            for (caller, callee), cost in self.inclusive.items()
            if rx.search(callee or "") and not rx.search(caller or "")
        )

    def calls_from(self, pattern, callees):
        """Inclusive cost of the direct calls from functions matching `pattern` to `callees`."""
        rx, inner = re.compile(pattern), re.compile(callees)
        return sum(
            cost
            for (caller, callee), cost in self.inclusive.items()
            if rx.search(caller or "") and inner.search(callee or "") and not rx.search(callee or "")
        )


def split_part(flag, text):
    name, sep, pattern = text.partition("=")
    if not sep or not name:
        sys.exit(f"{flag} {text!r}: expected NAME=REGEX")
    return name, pattern


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("profile")
    parser.add_argument("--part", action="append", default=[], metavar="NAME=REGEX")
    parser.add_argument("--minus", action="append", default=[], metavar="NAME=REGEX")
    args = parser.parse_args()
    profile = Profile(args.profile)
    rpcs = profile.calls_to(RPC_MARKER)
    if rpcs == 0:
        sys.exit(f"{args.profile}: no RPCs ({RPC_MARKER} never called): was the load running?")
    report = {"ir": profile.total, "rpcs": rpcs, "ir_per_rpc": profile.total / rpcs, "parts": {}}
    patterns = {}
    for part in args.part:
        name, pattern = split_part("--part", part)
        patterns[name] = pattern
        report["parts"][name] = profile.inclusive_of(pattern) / rpcs
    for minus in args.minus:
        name, callees = split_part("--minus", minus)
        if name not in patterns:
            sys.exit(f"--minus {minus!r}: no --part named {name!r}")
        report["parts"][name] -= profile.calls_from(patterns[name], callees) / rpcs
    print(json.dumps(report))


if __name__ == "__main__":
    main()
