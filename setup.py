"""Install script of the ``needle_planner`` ROS 2 package (ament_python).

Works both with ``colcon build`` (ROS 2 workspace; executables in ``lib/needle_planner`` so that
``ros2 run needle_planner planner_node`` finds them) and with ``pip install`` (console scripts).
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "needle_planner"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["needle_planner", "needle_planner.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/scenes", glob("config/scenes/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/rviz", glob("rviz/*.rviz")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    python_requires=">=3.10",
    maintainer="needle_planner maintainers",
    maintainer_email="maintainers@users.noreply.needleplanner.example",
    description=(
        "Simulation and planning of steerable bevel-tip needle insertion in 2D soft tissue"
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "planner_node = needle_planner.nodes.planner_node:main",
            "simulation_node = needle_planner.nodes.simulation_node:main",
            "needle-planner = needle_planner.cli.main:main",
        ],
    },
)
