"""symrl_utils/rlhf_tasks.py: the RLHF tasks' dataset readers read every local format into the same rows (a hub id
goes through the same `datasets` path as .json and .parquet), refuse another file type in one line, and give the
offline corpora in a fixed order. (ROUGE-L and the win rates are checked against hand-computed values in
tests/test_rlhf_tldr_math.py.)"""

import csv
import json
import os

import pytest

from symrl_utils import rlhf_tasks

ROWS = [{"text": "a good film", "label": "1"}, {"text": 'a "bad", long film', "label": "0"}]


def test_csv_and_jsonl_give_the_same_rows(tmp_path):
    with open(tmp_path / "d.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=["text", "label"])
        writer.writeheader()
        writer.writerows(ROWS)
    (tmp_path / "d.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ROWS) + "\n", encoding="utf-8")
    assert rlhf_tasks.read_rows(str(tmp_path / "d.csv")) == ROWS
    assert rlhf_tasks.read_rows(str(tmp_path / "d.jsonl")) == ROWS  # the blank last line is not a row


def test_an_empty_file_is_no_rows_and_its_meaning_is_the_scripts(tmp_path):
    (tmp_path / "e.csv").write_text("text,label\n", encoding="utf-8")
    assert rlhf_tasks.read_rows(str(tmp_path / "e.csv")) == []


@pytest.mark.slow  # imports `datasets`
def test_another_file_type_is_one_line(tmp_path):
    (tmp_path / "d.txt").write_text("a good film\n")
    with pytest.raises(ValueError, match=r"unsupported file type .*use \.csv, \.jsonl, \.json or \.parquet"):
        rlhf_tasks.read_rows(str(tmp_path / "d.txt"))


@pytest.mark.slow  # imports `datasets`
def test_json_and_parquet_give_the_same_rows(tmp_path, monkeypatch):
    import datasets
    import pyarrow as pa
    import pyarrow.parquet as pq

    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", str(tmp_path / "cache"))  # not the user's cache
    (tmp_path / "d.json").write_text(json.dumps(ROWS), encoding="utf-8")
    pq.write_table(pa.Table.from_pylist(ROWS), tmp_path / "d.parquet")
    assert rlhf_tasks.read_rows(str(tmp_path / "d.json")) == ROWS
    assert rlhf_tasks.read_rows(str(tmp_path / "d.parquet")) == ROWS


def test_the_offline_corpora_come_in_a_fixed_order(monkeypatch):
    texts, labels = rlhf_tasks.imdb_reviews()
    assert len(texts) == 25_000 and sum(labels) == 12_500 and set(labels) == {0, 1}  # IMDB's train reviews
    assert rlhf_tasks.imdb_reviews() == (texts, labels)
    documents, headlines, topics = rlhf_tasks.bbc_news()
    assert len(documents) == len(headlines) == len(topics) == 2089
    assert topics == sorted(topics)  # topic by topic, each topic's files in sorted order
    # a split seed names the same documents on every machine: not the order a filesystem lists the files in
    listdir = os.listdir
    monkeypatch.setattr(os, "listdir", lambda path: listdir(path)[::-1])
    assert rlhf_tasks.bbc_news() == (documents, headlines, topics)
