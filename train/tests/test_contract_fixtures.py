"""The contract fixtures (shared/data/contracts) that the Rust validator's tests run too
(shared/src/contract.rs, `the_shared_fixtures`): every valid one is accepted, every invalid one
refused with a SchemaError naming the field its file name gives (`<field>--<why>.json`), so the
two validators cannot drift apart unnoticed."""

import glob
import json
import os
import unittest

from x2c_train import schema

FIXTURES = os.path.join(schema.REPO, "shared", "data", "contracts")


def cases(kind):
    paths = sorted(glob.glob(os.path.join(FIXTURES, kind, "*.json")))
    if not paths:
        raise AssertionError(f"no fixtures in {FIXTURES}/{kind}")
    for p in paths:
        with open(p) as f:
            yield os.path.basename(p)[: -len(".json")], json.load(f)


class ContractFixturesTest(unittest.TestCase):
    def test_valid_fixtures_are_accepted(self):
        n = 0
        for name, c in cases("valid"):
            with self.subTest(name):
                schema.validate_contract(c)
                n += 1
        self.assertGreaterEqual(n, 4)

    def test_each_invalid_fixture_is_refused_naming_its_field(self):
        n = 0
        for name, c in cases("invalid"):
            field = name.split("--", 1)[0]
            with self.subTest(name):
                with self.assertRaises(schema.SchemaError) as e:
                    schema.validate_contract(c)
                self.assertIn(f"`{field}`", str(e.exception))
                n += 1
        self.assertGreaterEqual(n, 20)


if __name__ == "__main__":
    unittest.main()
