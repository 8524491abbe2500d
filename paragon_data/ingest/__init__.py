"""Ingest collected results into the workspace database (``paragon-data ingest``; docs/ingest.md).

``parse`` reads MTurk batch-results CSVs, QuestionFormAnswers XML and API JSON dumps into a staging
table; ``mturk_values`` parses MTurk's times, rewards and rates; ``load`` maps answers to tasks and
stores everything in one transaction per file.
"""
