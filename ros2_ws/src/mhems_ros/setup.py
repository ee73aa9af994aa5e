from setuptools import find_packages, setup

package_name = "mhems_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="mhems developers",
    maintainer_email="mhems@example.com",
    description="ROS 2 nodes of the mhems flywheel-hybrid EMS emulation.",
    license="Apache-2.0",
    entry_points={
        # one executable per node (ros2 run mhems_ros <name>); the launcher runs them with
        # python -m mhems_ros.nodes.<module>
        "console_scripts": [
            "recorder_node = mhems_ros.nodes.recorder:main",
            "bag_player_node = mhems_ros.nodes.bag_player:main",
            "cycle_player_node = mhems_ros.nodes.cycle_player:main",
            "plant_node = mhems_ros.nodes.plant:main",
            "ems_node = mhems_ros.nodes.ems:main",
            "live_bridge_node = mhems_ros.nodes.live_bridge:main",
        ],
    },
)
