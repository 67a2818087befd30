"""ROS recordings: scans and poses out of ROS 1 bags and ROS 2 bags (sqlite3, mcap) with ``rosbags``
(the optional extra ``ros``; pure Python, no ROS install). The message decoding itself is in
``model/pointcloud2.py``; ``service/replay.py`` drives the service with what is read here."""
