"""Build script of the ament_python package mpc_privacy_attack."""

from glob import glob

from setuptools import find_packages, setup

package_name = "mpc_privacy_attack"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["data/*.yaml", "studies/templates/*.j2", "studies/examples/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="mpc-privacy developers",
    maintainer_email="dev@mpc-privacy.invalid",
    description="The eavesdropper that learns A, B and eigenvalues from what the cloud sees; rosbag2 recording with rosbags; offline analysis and the paper's figures.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["eavesdropper = mpc_privacy_attack.executables:eavesdropper", "recorder = mpc_privacy_attack.executables:recorder", "mpc-privacy = mpc_privacy_attack.system.cli:main"]},
)
