"""ament_python package setup for mptf_ros (also installable with plain pip)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "mptf_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/models", glob("models/*.pt") + glob("models/*.validated.json") + glob("models/*.md")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="mptf_ros developers",
    maintainer_email="dev@mptf-ros.invalid",
    description="MPTF-Net LiDAR place recognition as a ROS 2 loop-closure node.",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "place_recognizer = mptf_ros.ros.place_recognizer_node:main",
            "pose_graph = mptf_ros.ros.pose_graph_node:main",
            "mptf = mptf_ros.cli.main:main",
        ],
    },
)
