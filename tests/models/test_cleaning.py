"""Matching spurs removed from matched paths before learning."""

import itertools

import numpy as np

from models.matching.cleaning import clean_path, spur_count
from tests.models.tiny import network_from_links, two_way

# A street A–B–C–D with a side street B–E, all two-way; U-turns allowed only where a street ends (E, A, D).
NODES = {"A": (0.0, 0.0), "B": (200.0, 0.0), "C": (400.0, 0.0), "D": (600.0, 0.0), "E": (200.0, 150.0)}
LINKS = [*two_way("A", "B"), *two_way("B", "C"), *two_way("C", "D"), *two_way("B", "E")]


def path(segment, *names):
    return np.array([segment[(a, b)] for a, b in itertools.pairwise(names)], dtype=np.int64)


def test_spurs_and_back_and_forth_runs_go_and_real_paths_stay():
    network, _, segment = network_from_links(NODES, LINKS, u_turns="dead_ends")
    # Into the side street and straight back out, then on: the spur goes.
    spur = path(segment, "A", "B", "E", "B", "C", "D")
    cleaned = clean_path(network, spur)
    assert list(cleaned) == list(path(segment, "A", "B", "C", "D"))
    network.path_turns(cleaned)  # still joined by turns
    assert spur_count(network, spur) == 2
    # A path without U-turns, and one whose U-turn it needs (the only way back), are kept as they are.
    straight = path(segment, "A", "B", "C", "D")
    assert list(clean_path(network, straight)) == list(straight)
    # C→B, B→E, E→B, B→A: the turn C→B → B→A exists, so the side-street spur goes.
    assert list(clean_path(network, path(segment, "C", "B", "E", "B", "A"))) == list(path(segment, "C", "B", "A"))
    # B→C, C→D, D→C, C→B turns back at the dead end D: there is no U-turn at C (B→C → C→B), so it stays.
    turn_back = path(segment, "B", "C", "D", "C", "B")
    assert list(clean_path(network, turn_back)) == list(turn_back)
