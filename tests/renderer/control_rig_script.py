"""Helper for test_control_rig_blender.py (runs in its own process): load a rig as registration does and
print RESULT {json}: whether it looks like a control rig, each bone's facts, and the candidates below the
head with the control-rig rules on (with and without tweakers) and off.

Usage: python control_rig_script.py RIG
"""

import json
import sys
import tempfile
from dataclasses import asdict

from rigfit_renderer import control_rig, controls, registration
from rigfit_renderer.rig_facts import bone_facts


def main(rig_path: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rig = registration.load(rig_path, tmp, None, None)
        head = registration.find_head(rig, None)
        facts = bone_facts(rig.arm)

        def cands(f, tweakers=False):
            kept, excluded = controls.candidates(rig.tree, head.bone, None, None, f, tweakers)
            return {"kept": kept, "excluded": [[e.name, e.reason] for e in excluded]}

        out = {"control_rig": control_rig.looks_like_control_rig(facts), "head": head.bone,
               "facts": {b: {k: (sorted(v) if isinstance(v, frozenset) else v) for k, v in asdict(f).items()}
                         for b, f in facts.items()},
               "rules_on": cands(facts), "rules_on_tweakers": cands(facts, True), "rules_off": cands(None)}
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
