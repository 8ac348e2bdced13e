"""Install vhmpc_ros: the guidance core, the message adapters, the simulated plant and their nodes."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = "vhmpc_ros"

setup(
    name=PACKAGE_NAME,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench", "bench.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE_NAME}"]),
        (f"share/{PACKAGE_NAME}", ["package.xml"]),
        (f"share/{PACKAGE_NAME}/config", sorted(glob("config/*.yaml"))),
    ],
    # ROS 2 packages (rclpy, the message packages) are deliberately absent: they come
    # from /opt/ros on the ROS path and from requirements.txt on the pip path.
    install_requires=["setuptools", "numpy", "casadi", "scipy", "matplotlib", "PyYAML"],
    python_requires=">=3.11",
    zip_safe=False,
    maintainer="vhmpc_ros maintainers",
    maintainer_email="maintainers@vhmpc-ros.org",
    description="Variable-horizon pseudospectral MPC waypoint guidance for quadrotors on ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "planner = vhmpc_ros.ros.planner_node:entry",
            "plant = sim_plant.plant_node:entry",
            "vhmpc = vhmpc_ros.tools.cli:entry",
        ],
    },
)
