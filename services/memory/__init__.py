"""The memory service: action-perception pairs, one STM per model, LTM in SQLite."""
