"""Print the mission reference (every key, its default, what it means) as a Markdown table for the README.

    .venv/bin/python tools/mission_reference.py
"""

from offboard.kernel.mission import describe


def main() -> None:
    print("| key | default | meaning |")
    print("| --- | --- | --- |")
    for name, default, doc in describe():
        print(f"| `{name}` | `{default}` | {doc} |")


if __name__ == "__main__":
    main()
