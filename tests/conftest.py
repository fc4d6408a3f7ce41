import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def pytest_collection_modifyitems(items):
    # lint first (tests/test_lint.py): seconds, and a failure there is worth seeing before the end-to-end runs
    items.sort(key=lambda item: item.path.name != "test_lint.py")
